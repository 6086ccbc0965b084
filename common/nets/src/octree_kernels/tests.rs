use super::*;
use tch::{Device, Kind, Tensor};

/// A random level: `octets` blocks over `rows` input rows (plus the zero row), about half of
/// the block entries on the sentinel, as in real octrees.
struct Case {
    octets: usize,
    rows: usize,
    cin: usize,
    cout: usize,
    /// `[rows + 1, cin]`, last row zero.
    input: Tensor,
    block_rows: Vec<i64>,
    /// `[cout, cin, 3, 3, 3]`.
    weight: Tensor,
    /// `[octets, cout]`, a quarter of it zero (ReLUs that were off).
    grad: Tensor,
}

fn case(octets: usize, rows: usize, cin: usize, cout: usize, seed: i64) -> Case {
    tch::manual_seed(seed);
    let input = Tensor::randn([rows as i64 + 1, cin as i64], (Kind::Float, Device::Cpu));
    let _ = input.get(rows as i64).zero_();
    let picks = Tensor::randint(
        rows as i64,
        [(octets * BLOCK) as i64],
        (Kind::Int64, Device::Cpu),
    );
    let empty = Tensor::rand([(octets * BLOCK) as i64], (Kind::Float, Device::Cpu)).lt(0.5);
    let block_rows: Vec<i64> =
        Vec::try_from(picks.where_self(&empty.logical_not(), &Tensor::from(rows as i64))).unwrap();
    let weight = Tensor::randn(
        [cout as i64, cin as i64, 3, 3, 3],
        (Kind::Float, Device::Cpu),
    );
    let grad = Tensor::randn([octets as i64, cout as i64], (Kind::Float, Device::Cpu))
        * Tensor::rand([octets as i64, cout as i64], (Kind::Float, Device::Cpu)).gt(0.25);
    Case {
        octets,
        rows,
        cin,
        cout,
        input,
        block_rows,
        weight,
        grad,
    }
}

/// `(argmax, d weight, d input rows)` through libtorch's autograd: gather, conv3d, max_pool3d.
fn autograd(c: &Case) -> (Tensor, Tensor, Tensor) {
    let input = c.input.copy().set_requires_grad(true);
    let weight = c.weight.copy().set_requires_grad(true);
    let index = Tensor::from_slice(&c.block_rows);
    let blocks = Tensor::embedding(&input, &index, c.rows as i64, false, false)
        .view([c.octets as i64, 4, 4, 4, c.cin as i64])
        .permute([0, 4, 1, 2, 3]);
    let conv = blocks.conv3d(&weight, None::<Tensor>, [1, 1, 1], [0, 0, 0], [1, 1, 1], 1);
    let (pooled, argmax) =
        conv.max_pool3d_with_indices([2, 2, 2], [2, 2, 2], [0, 0, 0], [1, 1, 1], false);
    let pooled = pooled.reshape([c.octets as i64, -1]);
    (pooled * &c.grad).sum(Kind::Float).backward();
    (
        argmax.reshape([c.octets as i64, -1]).contiguous(),
        weight.grad(),
        input.grad(),
    )
}

fn input<'a>(c: &Case, rows: &'a [f32], block_rows: &'a [i64]) -> LevelInput<'a> {
    LevelInput {
        octets: c.octets,
        cin: c.cin,
        rows,
        block_rows,
        sentinel: c.rows as i64,
    }
}

fn floats(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.contiguous().view(-1)).unwrap()
}

fn ours(c: &Case, argmax: &Tensor, threads: usize, rows: bool) -> (Tensor, Option<Tensor>) {
    let (argmax, grad) = (
        Vec::<i64>::try_from(argmax.view(-1)).unwrap(),
        floats(&c.grad),
    );
    let (input_rows, weight_t) = (floats(&c.input), floats(&c.weight.permute([0, 2, 3, 4, 1])));
    let level = PooledLevel {
        input: input(c, &input_rows, &c.block_rows),
        cout: c.cout,
        argmax: &argmax,
        grad: &grad,
        weight: &weight_t,
    };
    let mut gw = vec![f32::NAN; c.cout * TAPS * c.cin];
    let mut gr = vec![f32::NAN; (c.rows + 1) * c.cin];
    pooled_level_backward(&level, threads, &mut gw, rows.then_some(&mut gr[..]));
    let gw = Tensor::from_slice(&gw)
        .view([c.cout as i64, 3, 3, 3, c.cin as i64])
        .permute([0, 4, 1, 2, 3]);
    (
        gw,
        rows.then(|| Tensor::from_slice(&gr).view([c.rows as i64 + 1, c.cin as i64])),
    )
}

/// Largest difference relative to the largest magnitude of `expected`.
fn relative_error(got: &Tensor, expected: &Tensor) -> f64 {
    let scale = expected.abs().max().double_value(&[]).max(1e-12);
    (got - expected).abs().max().double_value(&[]) / scale
}

/// The forward kernel gives conv3d + max_pool3d's values and children.
#[test]
fn forward_equals_conv3d_and_max_pool3d() {
    for (octets, rows, cin, cout, seed) in
        [(40, 90, 7, 32, 6), (25, 60, 32, 64, 7), (3, 5, 5, 3, 8)]
    {
        let c = case(octets, rows, cin, cout, seed);
        let blocks = Tensor::embedding(
            &c.input,
            &Tensor::from_slice(&c.block_rows),
            rows as i64,
            false,
            false,
        )
        .view([octets as i64, 4, 4, 4, cin as i64])
        .permute([0, 4, 1, 2, 3]);
        let (pooled, argmax) = blocks
            .conv3d(
                &c.weight,
                None::<Tensor>,
                [1, 1, 1],
                [0, 0, 0],
                [1, 1, 1],
                1,
            )
            .max_pool3d_with_indices([2, 2, 2], [2, 2, 2], [0, 0, 0], [1, 1, 1], false);
        let (pooled, argmax) = (
            pooled.reshape([octets as i64, -1]),
            argmax.reshape([octets as i64, -1]),
        );
        let (input_rows, weight) = (floats(&c.input), floats(&c.weight.permute([2, 3, 4, 1, 0])));
        for threads in [1, 2, 3] {
            let mut p = vec![f32::NAN; octets * cout];
            let mut a = vec![-1i64; octets * cout];
            pooled_level_forward(
                &input(&c, &input_rows, &c.block_rows),
                &weight,
                cout,
                threads,
                &mut p,
                &mut a,
            );
            let p = Tensor::from_slice(&p).view([octets as i64, cout as i64]);
            assert!(
                relative_error(&p, &pooled) < 1e-5,
                "cin {cin}, {threads} threads"
            );
            // Children agree wherever the two best are not a rounding error apart.
            let same = Tensor::from_slice(&a)
                .view([octets as i64, cout as i64])
                .eq_tensor(&argmax);
            let agree = same
                .to_kind(Kind::Float)
                .mean(Kind::Float)
                .double_value(&[]);
            assert!(agree > 0.99, "cin {cin}: children agree on {agree}");
        }
    }
}

#[test]
fn the_window_table_reads_each_childs_3x3x3_neighbourhood() {
    // Child 0 at (0,0,0) reads block (0..3)^3; child 7 at (1,1,1) reads (1..4)^3.
    assert_eq!(WINDOW[0][0], 0);
    assert_eq!(WINDOW[0][26], 2 * 16 + 2 * 4 + 2);
    assert_eq!(WINDOW[7][0], 16 + 4 + 1);
    assert_eq!(WINDOW[7][26], 63);
    assert_eq!(WINDOW[1][1], 2); // child x = 1, tap dx = 1
    assert_eq!(WINDOW[4][9], 2 * 16); // child z = 1, tap dz = 1
}

#[test]
fn gradients_equal_libtorchs_autograd_of_conv_and_pool() {
    for (octets, rows, cin, cout, seed) in
        [(40, 90, 7, 32, 1), (25, 60, 32, 64, 2), (1, 3, 5, 3, 3)]
    {
        let c = case(octets, rows, cin, cout, seed);
        let (argmax, dw, dinput) = autograd(&c);
        for threads in [1, 2, 3] {
            let (gw, gr) = ours(&c, &argmax, threads, true);
            let gr = gr.unwrap();
            assert!(
                relative_error(&gw, &dw) < 1e-5,
                "weight, cin {cin}, {threads} threads: {}",
                relative_error(&gw, &dw)
            );
            assert!(
                relative_error(&gr, &dinput) < 1e-5,
                "rows, cin {cin}, {threads} threads: {}",
                relative_error(&gr, &dinput)
            );
            assert_eq!(
                gr.get(rows as i64).abs().sum(Kind::Float).double_value(&[]),
                0.0,
                "sentinel row"
            );
            let (gw_only, none) = ours(&c, &argmax, threads, false);
            assert!(none.is_none());
            assert_eq!(
                relative_error(&gw_only, &gw),
                0.0,
                "the weight gradient without rows"
            );
        }
    }
}

/// The paired path of the constant sizes sums each output in the order of the one-child path:
/// the same bits, with sentinel entries mixed into the pairs (the cases' blocks hold both).
#[test]
fn children_in_pairs_give_the_bits_of_one_child_at_a_time() {
    for (cin, cout) in [(7, 32), (10, 32), (32, 64)] {
        let c = case(30, 70, cin, cout, 9);
        let (rows, weight) = (floats(&c.input), floats(&c.weight.permute([2, 3, 4, 1, 0])));
        let level = input(&c, &rows, &c.block_rows);
        let sentinels = c
            .block_rows
            .iter()
            .filter(|&&r| r == level.sentinel)
            .count();
        assert!(
            sentinels > 0 && sentinels < c.block_rows.len(),
            "{sentinels}"
        );
        let run = |paired: bool| {
            let (mut p, mut a) = (vec![0.0; c.octets * cout], vec![0; c.octets * cout]);
            match (paired, cin) {
                (false, _) => forward_octets_any(&level, &weight, 0, c.octets, &mut p, &mut a),
                (true, 7) => {
                    forward_octets_n::<7, 32>(&level, &weight, 0, c.octets, &mut p, &mut a)
                }
                (true, 10) => {
                    forward_octets_n::<10, 32>(&level, &weight, 0, c.octets, &mut p, &mut a)
                }
                (true, _) => {
                    forward_octets_n::<32, 64>(&level, &weight, 0, c.octets, &mut p, &mut a)
                }
            }
            (p, a)
        };
        assert!(run(true) == run(false), "cin {cin}, cout {cout}");
    }
}

#[test]
fn every_supported_vector_unit_gives_the_plain_result() {
    let units = Isa::coverage("octree kernels");
    for (cin, cout) in [(32, 64), (7, 32), (5, 3)] {
        let c = case(30, 70, cin, cout, 4);
        let (argmax, _, _) = autograd(&c);
        let argmax = Vec::<i64>::try_from(argmax.view(-1)).unwrap();
        let (input_rows, grad) = (floats(&c.input), floats(&c.grad));
        let weight_t = floats(&c.weight.permute([0, 2, 3, 4, 1]));
        let weight_f = floats(&c.weight.permute([2, 3, 4, 1, 0]));
        let level = PooledLevel {
            input: input(&c, &input_rows, &c.block_rows),
            cout,
            argmax: &argmax,
            grad: &grad,
            weight: &weight_t,
        };
        let run = |isa| {
            let mut gw = vec![0.0; cout * TAPS * cin];
            let mut gr = vec![0.0; (c.rows + 1) * cin];
            octets_backward(isa, &level, 0, c.octets, &mut gw, Some(&mut gr));
            let mut p = vec![0.0; c.octets * cout];
            let mut a = vec![0; c.octets * cout];
            forward_octets(
                isa,
                &level.input,
                &weight_f,
                cout,
                0,
                c.octets,
                &mut p,
                &mut a,
            );
            (gw, gr, p, a)
        };
        let plain = run(Isa::Baseline);
        for &isa in &units.covered {
            assert!(run(isa) == plain, "{isa:?}, cin {cin} ({units})");
        }
    }
}

/// Speed at the bench's sizes (128 octrees):
/// `cargo test --release -p nets octree_kernels_speed -- --ignored --nocapture`.
#[test]
#[ignore]
fn octree_kernels_speed() {
    for (octets, rows, cin, cout, with_rows) in
        [(2760, 11200, 32, 64, true), (11200, 40000, 7, 32, false)]
    {
        let c = case(octets, rows, cin, cout, 5);
        let input_rows = floats(&c.input);
        let weight_t = floats(&c.weight.permute([0, 2, 3, 4, 1]));
        let weight_f = floats(&c.weight.permute([2, 3, 4, 1, 0]));
        let argmax: Vec<i64> = (0..octets * cout)
            .map(|i| ((i * 7919) >> 3) as i64 % 8)
            .collect();
        let grad: Vec<f32> = (0..octets * cout)
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let level = PooledLevel {
            input: input(&c, &input_rows, &c.block_rows),
            cout,
            argmax: &argmax,
            grad: &grad,
            weight: &weight_t,
        };
        let mut gw = vec![0.0; cout * TAPS * cin];
        let mut gr = vec![0.0; (rows + 1) * cin];
        let (mut p, mut a) = (vec![0.0; octets * cout], vec![0; octets * cout]);
        for threads in [1, 2] {
            let median = |f: &mut dyn FnMut()| {
                let mut times: Vec<f64> = (0..9)
                    .map(|_| {
                        let t = std::time::Instant::now();
                        f();
                        t.elapsed().as_secs_f64() * 1e3
                    })
                    .collect();
                times.sort_by(f64::total_cmp);
                times[4]
            };
            let backward = median(&mut || {
                pooled_level_backward(&level, threads, &mut gw, with_rows.then_some(&mut gr[..]))
            });
            let forward = median(&mut || {
                pooled_level_forward(&level.input, &weight_f, cout, threads, &mut p, &mut a)
            });
            println!(
                "cin {cin}: {threads} threads: forward {forward:.1} ms, backward {backward:.1} ms"
            );
        }
    }
}
