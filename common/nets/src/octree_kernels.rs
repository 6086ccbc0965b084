//! An octree convolution level followed by its max-pool, written out for the CPU.
//!
//! Forward ([`pooled_level_forward`]): the convolution at the 8 children of each octet reads
//! only the block entries that are not the zero row (about half of them here, which a dense
//! conv3d multiplies anyway), then keeps the max over the children and which child it was.
//!
//! Backward ([`pooled_level_backward`]): pooling keeps one child of each octet per output
//! channel, so of the 8 children's conv outputs only that one receives a gradient; libtorch's
//! conv3d backward still computes all 8 (7/8 of its arithmetic on zeros). Here each (octet,
//! channel) with a non-zero gradient adds its 3x3x3 input window to that channel's weight
//! gradient and, when asked, the channel's weights to the window's input gradient: 8x less
//! arithmetic, and sentinel rows are skipped.

use crate::omp;
use crate::simd::{kernel, Isa};

/// Kernel offsets of a 3x3x3 window, `dz * 9 + dy * 3 + dx` (conv3d's weight layout).
const TAPS: usize = 27;
/// Entries of an octet's 4x4x4 block ([`super::octree_index`]), `z * 16 + y * 4 + x`.
const BLOCK: usize = 64;

/// `WINDOW[child][tap]`: the block entry that child `z * 4 + y * 2 + x` (max_pool3d's index over
/// the 2x2x2 children) reads at kernel offset `tap`.
const WINDOW: [[usize; TAPS]; 8] = {
    let mut w = [[0; TAPS]; 8];
    let mut c = 0;
    while c < 8 {
        let (cz, cy, cx) = (c >> 2, (c >> 1) & 1, c & 1);
        let mut t = 0;
        while t < TAPS {
            let (dz, dy, dx) = (t / 9, (t / 3) % 3, t % 3);
            w[c][t] = (cz + dz) * 16 + (cy + dy) * 4 + (cx + dx);
            t += 1;
        }
        c += 1;
    }
    w
};

/// The input of one convolution level: its rows and each octet's 4x4x4 block of row indices.
pub struct LevelInput<'a> {
    pub octets: usize,
    pub cin: usize,
    /// `[rows, cin]`, row-major; the `sentinel` row is zero.
    pub rows: &'a [f32],
    /// `[octets * 64]`: the input row of each block entry.
    pub block_rows: &'a [i64],
    pub sentinel: i64,
}

impl LevelInput<'_> {
    fn row(&self, o: usize, b: usize) -> &[f32] {
        let r = self.block_rows[o * BLOCK + b] as usize;
        &self.rows[r * self.cin..(r + 1) * self.cin]
    }

    fn check(&self) {
        assert_eq!(self.block_rows.len(), self.octets * BLOCK, "block_rows");
        assert_eq!(self.rows.len() % self.cin.max(1), 0, "rows");
        // Block rows out of range stop at the slice bounds of `row`.
        let n = (self.rows.len() / self.cin.max(1)) as i64;
        assert!(
            (0..n).contains(&self.sentinel),
            "sentinel row {} of {n}",
            self.sentinel
        );
    }
}

/// One pooled convolution level as its forward pass left it, all row-major.
pub struct PooledLevel<'a> {
    pub input: LevelInput<'a>,
    pub cout: usize,
    /// `[octets, cout]`: the child (0..8) each pooled value came from.
    pub argmax: &'a [i64],
    /// `[octets, cout]`: d loss / d pooled value, the ReLU's mask applied (zero where the
    /// ReLU was off).
    pub grad: &'a [f32],
    /// `[cout, 27, cin]`: the kernel with the input channel innermost.
    pub weight: &'a [f32],
}

/// The forward pass of one level: the convolution at the 8 children of each octet and the max
/// over them, `pooled` `[octets, cout]` and the child it came from, `argmax` (the first of
/// equal values, as max_pool3d). `weight` is `[27, cin, cout]` (tap-major, output innermost).
/// Only block entries off the sentinel are read (about half of a block is empty).
pub fn pooled_level_forward(
    input: &LevelInput,
    weight: &[f32],
    cout: usize,
    threads: usize,
    pooled: &mut [f32],
    argmax: &mut [i64],
) {
    input.check();
    assert!(cout > 0, "output channels");
    assert_eq!(weight.len(), TAPS * input.cin * cout, "weight");
    assert_eq!(pooled.len(), input.octets * cout, "pooled");
    assert_eq!(argmax.len(), input.octets * cout, "argmax");
    if input.octets == 0 {
        return;
    }
    // Part k holds octets k * per ..; thread t of n takes parts t, t + n, ...
    let threads = threads.clamp(1, input.octets);
    let per = input.octets.div_ceil(threads);
    type Part<'a> = std::sync::Mutex<(usize, &'a mut [f32], &'a mut [i64])>;
    let parts: Vec<Part> = pooled
        .chunks_mut(per * cout)
        .zip(argmax.chunks_mut(per * cout))
        .enumerate()
        .map(|(k, (p, a))| std::sync::Mutex::new((k * per, p, a)))
        .collect();
    omp::parallel(threads, |t, n| {
        for part in parts.iter().skip(t).step_by(n.max(1)) {
            let mut guard = part.lock().expect("own part");
            let (lo, p, a) = &mut *guard;
            let hi = *lo + p.len() / cout;
            forward_octets(Isa::best(), input, weight, cout, *lo, hi, p, a);
        }
    });
}

kernel! {
    /// Octets `lo..hi` of [`pooled_level_forward`] into `pooled` / `argmax` (their rows only).
    fn forward_octets(
        input: &LevelInput,
        weight: &[f32],
        cout: usize,
        lo: usize,
        hi: usize,
        pooled: &mut [f32],
        argmax: &mut [i64],
    ) {
        match (input.cin, cout) {
            (7, 32) => forward_octets_n::<7, 32>(input, weight, lo, hi, pooled, argmax),
            // The perception network's depth 4 (features and coordinates).
            (10, 32) => forward_octets_n::<10, 32>(input, weight, lo, hi, pooled, argmax),
            (32, 64) => forward_octets_n::<32, 64>(input, weight, lo, hi, pooled, argmax),
            _ => forward_octets_any(input, weight, lo, hi, pooled, argmax),
        }
    }
}

/// [`forward_octets`] for `CIN` inputs and `COUT` outputs (a multiple of [`CHUNK`]). The
/// children go in pairs and the outputs in chunks of [`CHUNK`]: each weight row loaded
/// serves both children of a pair (half the weight traffic of one child at a time, which is
/// what bounds this loop), and the pair's accumulators stay in vector registers. A tap where one
/// child of the pair reads the sentinel runs for the other child alone. Each output sums its
/// taps and input channels in the same order either way.
#[inline(always)]
fn forward_octets_n<const CIN: usize, const COUT: usize>(
    input: &LevelInput,
    weight: &[f32],
    lo: usize,
    hi: usize,
    pooled: &mut [f32],
    argmax: &mut [i64],
) {
    const { assert!(COUT.is_multiple_of(CHUNK) && CIN > 0) };
    let missing = |o: usize, b: usize| input.block_rows[o * BLOCK + b] == input.sentinel;
    for o in lo..hi {
        let out = &mut pooled[(o - lo) * COUT..(o - lo + 1) * COUT];
        let arg = &mut argmax[(o - lo) * COUT..(o - lo + 1) * COUT];
        for pair in 0..4 {
            let (c0, c1) = (2 * pair, 2 * pair + 1);
            for chunk in (0..COUT).step_by(CHUNK) {
                let (mut acc0, mut acc1) = ([0f32; CHUNK], [0f32; CHUNK]);
                for tap in 0..TAPS {
                    let (b0, b1) = (WINDOW[c0][tap], WINDOW[c1][tap]);
                    let w = &weight[tap * CIN * COUT + chunk..(tap + 1) * CIN * COUT];
                    match (missing(o, b0), missing(o, b1)) {
                        (true, true) => {}
                        (false, true) => accumulate::<CIN, COUT>(input.row(o, b0), w, &mut acc0),
                        (true, false) => accumulate::<CIN, COUT>(input.row(o, b1), w, &mut acc1),
                        (false, false) => {
                            let (x0, x1) = (&input.row(o, b0)[..CIN], &input.row(o, b1)[..CIN]);
                            for ci in 0..CIN {
                                let wr = &w[ci * COUT..ci * COUT + CHUNK];
                                let (v0, v1) = (x0[ci], x1[ci]);
                                for j in 0..CHUNK {
                                    acc0[j] = v0.mul_add(wr[j], acc0[j]);
                                    acc1[j] = v1.mul_add(wr[j], acc1[j]);
                                }
                            }
                        }
                    }
                }
                let (out, arg) = (
                    &mut out[chunk..chunk + CHUNK],
                    &mut arg[chunk..chunk + CHUNK],
                );
                pool(c0, &acc0, out, arg);
                pool(c1, &acc1, out, arg);
            }
        }
    }
}

/// Output channels per accumulator of [`forward_octets_n`]: 4 AVX2 registers per child.
const CHUNK: usize = 32;

/// `acc += x · w` over `CIN` input channels; `w` starts at the chunk's first output of the
/// tap's `[CIN, COUT]` weights.
#[inline(always)]
fn accumulate<const CIN: usize, const COUT: usize>(x: &[f32], w: &[f32], acc: &mut [f32; CHUNK]) {
    for (ci, &v) in x[..CIN].iter().enumerate() {
        let wr = &w[ci * COUT..ci * COUT + CHUNK];
        for j in 0..CHUNK {
            acc[j] = v.mul_add(wr[j], acc[j]);
        }
    }
}

/// Max-pools child `c`'s convolution outputs into `out`, noting the child in `arg` where it
/// is larger (children come in order, so equal values keep the first, as max_pool3d).
#[inline(always)]
fn pool(c: usize, acc: &[f32], out: &mut [f32], arg: &mut [i64]) {
    if c == 0 {
        out.copy_from_slice(acc);
        arg.fill(0);
    } else {
        for ((o, a), &v) in out.iter_mut().zip(arg.iter_mut()).zip(acc) {
            if v > *o {
                *o = v;
                *a = c as i64;
            }
        }
    }
}

/// [`forward_octets`] for any sizes, one child at a time.
#[inline(always)]
fn forward_octets_any(
    input: &LevelInput,
    weight: &[f32],
    lo: usize,
    hi: usize,
    pooled: &mut [f32],
    argmax: &mut [i64],
) {
    let cin = input.cin;
    let cout = pooled.len() / (hi - lo).max(1);
    let mut acc = vec![0f32; cout];
    for o in lo..hi {
        let out = &mut pooled[(o - lo) * cout..(o - lo + 1) * cout];
        let arg = &mut argmax[(o - lo) * cout..(o - lo + 1) * cout];
        for (c, window) in WINDOW.iter().enumerate() {
            acc.fill(0.0);
            for (tap, &b) in window.iter().enumerate() {
                if input.block_rows[o * BLOCK + b] == input.sentinel {
                    continue;
                }
                let x = &input.row(o, b)[..cin];
                let w = &weight[tap * cin * cout..(tap + 1) * cin * cout];
                for (ci, &xv) in x.iter().enumerate() {
                    for (a, &wv) in acc.iter_mut().zip(&w[ci * cout..(ci + 1) * cout]) {
                        *a = xv.mul_add(wv, *a);
                    }
                }
            }
            pool(c, &acc, out, arg);
        }
    }
}

/// Gradients of one level: `grad_weight` `[cout, 27, cin]` (overwritten) and, when given,
/// `grad_rows` `[rows, cin]` (overwritten; the sentinel row stays zero) for the level's input.
/// Runs on `threads` of libtorch's pool; the result depends on the thread count only through
/// the order of the final sum of the threads' partial weight gradients.
pub fn pooled_level_backward(
    level: &PooledLevel,
    threads: usize,
    grad_weight: &mut [f32],
    mut grad_rows: Option<&mut [f32]>,
) {
    let (cin, cout) = (level.input.cin, level.cout);
    let octets = level.input.octets;
    level.input.check();
    let wlen = cout * TAPS * cin;
    assert_eq!(grad_weight.len(), wlen, "grad_weight");
    assert_eq!(level.weight.len(), wlen, "weight");
    assert_eq!(level.argmax.len(), octets * cout, "argmax");
    assert_eq!(level.grad.len(), octets * cout, "grad");
    let rows_len = grad_rows.as_ref().map_or(0, |g| g.len());
    if grad_rows.is_some() {
        assert_eq!(rows_len, level.input.rows.len(), "grad_rows");
    }
    let threads = threads.clamp(1, octets.max(1));
    // Each thread sums into its own buffers, added up in thread order afterwards.
    let partial: Vec<std::sync::Mutex<(Vec<f32>, Vec<f32>)>> = (0..threads)
        .map(|_| std::sync::Mutex::new((vec![0.0; wlen], vec![0.0; rows_len])))
        .collect();
    let with_rows = grad_rows.is_some();
    omp::parallel(threads, |t, n| {
        let (lo, hi) = omp::share(octets, t, n.min(threads));
        if t >= threads {
            return;
        }
        let mut guard = partial[t].lock().expect("own buffer");
        let (gw, gr) = &mut *guard;
        octets_backward(Isa::best(), level, lo, hi, gw, with_rows.then_some(gr));
    });
    let mut parts = partial.into_iter().map(|m| m.into_inner().expect("joined"));
    let (gw0, gr0) = parts.next().expect("one thread at least");
    grad_weight.copy_from_slice(&gw0);
    if let Some(rows) = grad_rows.as_deref_mut() {
        rows.copy_from_slice(&gr0);
    }
    for (gw, gr) in parts {
        add(Isa::best(), &gw, grad_weight);
        if let Some(rows) = grad_rows.as_deref_mut() {
            add(Isa::best(), &gr, rows);
        }
    }
}

kernel! {
    fn add(x: &[f32], y: &mut [f32]) {
        for (y, &x) in y.iter_mut().zip(x) {
            *y += x;
        }
    }
}

/// Contributions summed in one pass over their destination (fewer loads and stores of it).
const FUSED: usize = 4;

/// `y += sum_i g[i] * x[i]`, the terms added in order.
#[inline(always)]
fn axpy_n(g: &[f32], x: &[&[f32]], y: &mut [f32]) {
    let n = y.len();
    match g.len() {
        4 => {
            let (x0, x1, x2, x3) = (&x[0][..n], &x[1][..n], &x[2][..n], &x[3][..n]);
            for j in 0..n {
                y[j] = (((y[j] + g[0] * x0[j]) + g[1] * x1[j]) + g[2] * x2[j]) + g[3] * x3[j];
            }
        }
        _ => {
            for (&g, x) in g.iter().zip(x) {
                for (y, &x) in y.iter_mut().zip(&x[..n]) {
                    *y += g * x;
                }
            }
        }
    }
}

kernel! {
    /// Octets `lo..hi` of [`pooled_level_backward`], summed into `gw` (and `gr`).
    fn octets_backward(
        level: &PooledLevel,
        lo: usize,
        hi: usize,
        gw: &mut [f32],
        gr: Option<&mut Vec<f32>>,
    ) {
        // The thesis network's input widths get copies and loops of constant length.
        match level.input.cin {
            32 => octets_backward_cin::<32>(level, lo, hi, gw, gr),
            7 => octets_backward_cin::<7>(level, lo, hi, gw, gr),
            _ => octets_backward_cin::<0>(level, lo, hi, gw, gr),
        }
    }
}

/// [`octets_backward`] for `CIN` input channels (0: the level's own).
#[inline(always)]
fn octets_backward_cin<const CIN: usize>(
    level: &PooledLevel,
    lo: usize,
    hi: usize,
    gw: &mut [f32],
    gr: Option<&mut Vec<f32>>,
) {
    {
        let input = &level.input;
        let (cin, cout) = (if CIN == 0 { input.cin } else { CIN }, level.cout);
        let win = TAPS * cin;
        // The 3x3x3 input window of each child of FUSED octets; one octet's input gradient,
        // per child window and per block entry.
        let mut windows = vec![0f32; FUSED * 8 * win];
        let mut grad_window = vec![0f32; win];
        let mut grad_block = vec![0f32; BLOCK * cin];
        let mut gr = gr;
        let mut group = lo;
        while group < hi {
            let end = (group + FUSED).min(hi);
            for (i, o) in (group..end).enumerate() {
                let mut used = [false; 8];
                for &c in &level.argmax[o * cout..(o + 1) * cout] {
                    used[c as usize & 7] = true;
                }
                for c in (0..8).filter(|&c| used[c]) {
                    let w = &mut windows[(i * 8 + c) * win..(i * 8 + c + 1) * win];
                    for (tap, &b) in WINDOW[c].iter().enumerate() {
                        w[tap * cin..(tap + 1) * cin].copy_from_slice(&input.row(o, b)[..cin]);
                    }
                }
            }
            // Weight gradient: each channel's row once per group of octets.
            for co in 0..cout {
                let mut g = [0f32; FUSED];
                let mut x: [&[f32]; FUSED] = [&[]; FUSED];
                let mut n = 0;
                for (i, o) in (group..end).enumerate() {
                    let gi = level.grad[o * cout + co];
                    if gi != 0.0 {
                        let c = level.argmax[o * cout + co] as usize & 7;
                        g[n] = gi;
                        x[n] = &windows[(i * 8 + c) * win..(i * 8 + c + 1) * win];
                        n += 1;
                    }
                }
                axpy_n(&g[..n], &x[..n], &mut gw[co * win..(co + 1) * win]);
            }
            let Some(rows) = gr.as_deref_mut() else {
                group = end;
                continue;
            };
            // Input gradient: per octet, each child's window sums the weights of the channels
            // it pooled (FUSED per pass) and is added into the block; then the block's entries
            // that are not the zero row go to their rows.
            for o in group..end {
                let grad = &level.grad[o * cout..(o + 1) * cout];
                let argmax = &level.argmax[o * cout..(o + 1) * cout];
                grad_block.fill(0.0);
                for (c, window) in WINDOW.iter().enumerate() {
                    let mut g = [0f32; FUSED];
                    let mut x: [&[f32]; FUSED] = [&[]; FUSED];
                    let (mut n, mut any) = (0, false);
                    for co in 0..cout {
                        if argmax[co] as usize & 7 != c || grad[co] == 0.0 {
                            continue;
                        }
                        if !any {
                            grad_window.fill(0.0);
                            any = true;
                        }
                        g[n] = grad[co];
                        x[n] = &level.weight[co * win..(co + 1) * win];
                        n += 1;
                        if n == FUSED {
                            axpy_n(&g, &x, &mut grad_window);
                            n = 0;
                        }
                    }
                    if !any {
                        continue;
                    }
                    axpy_n(&g[..n], &x[..n], &mut grad_window);
                    for (tap, &b) in window.iter().enumerate() {
                        let src = &grad_window[tap * cin..(tap + 1) * cin];
                        for (y, &x) in grad_block[b * cin..(b + 1) * cin].iter_mut().zip(src) {
                            *y += x;
                        }
                    }
                }
                let block_rows = &input.block_rows[o * BLOCK..(o + 1) * BLOCK];
                for (b, &r) in block_rows.iter().enumerate() {
                    if r == input.sentinel {
                        continue;
                    }
                    let r = r as usize;
                    let src = &grad_block[b * cin..(b + 1) * cin];
                    for (y, &x) in rows[r * cin..(r + 1) * cin].iter_mut().zip(src) {
                        *y += x;
                    }
                }
            }
            group = end;
        }
    }
}

#[cfg(test)]
mod tests;
