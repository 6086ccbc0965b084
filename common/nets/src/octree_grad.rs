//! The backward pass of an octree convolution level followed by its max-pool, written out (CPU).
//!
//! Pooling keeps one child of each octet per output channel, so of the 8 children's conv
//! outputs only the arg-max one receives a gradient; libtorch's conv3d backward still computes
//! all 8 (7/8 of its arithmetic on zeros). Here each (octet, channel) with a non-zero gradient
//! adds its 3x3x3 input window to that channel's weight gradient and, when asked, the channel's
//! weights to the window's input gradient: 8x less arithmetic, and sentinel rows are skipped.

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

/// One pooled convolution level as its forward pass left it, all row-major.
pub struct PooledLevel<'a> {
    pub octets: usize,
    pub cin: usize,
    pub cout: usize,
    /// `[octets, 64, cin]`: each octet's gathered block (sentinel entries hold zeros).
    pub blocks: &'a [f32],
    /// `[octets * 64]`: the input row of each block entry; `sentinel` is the zero row.
    pub block_rows: &'a [i64],
    pub sentinel: i64,
    /// `[octets, cout]`: the child (0..8) each pooled value came from.
    pub argmax: &'a [i64],
    /// `[octets, cout]`: d loss / d pooled value (before the ReLU's mask is applied: zero where
    /// the ReLU was off).
    pub grad: &'a [f32],
    /// `[cout, 27, cin]`: the kernel with the input channel innermost.
    pub weight: &'a [f32],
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
    let (cin, cout) = (level.cin, level.cout);
    let wlen = cout * TAPS * cin;
    assert_eq!(grad_weight.len(), wlen, "grad_weight");
    assert_eq!(level.weight.len(), wlen, "weight");
    assert_eq!(level.blocks.len(), level.octets * BLOCK * cin, "blocks");
    assert_eq!(level.block_rows.len(), level.octets * BLOCK, "block_rows");
    assert_eq!(level.argmax.len(), level.octets * cout, "argmax");
    assert_eq!(level.grad.len(), level.octets * cout, "grad");
    let rows_len = grad_rows.as_ref().map_or(0, |g| g.len());
    let threads = threads.clamp(1, level.octets.max(1));
    // Each thread sums into its own buffers, added up in thread order afterwards.
    let partial: Vec<std::sync::Mutex<(Vec<f32>, Vec<f32>)>> = (0..threads)
        .map(|_| std::sync::Mutex::new((vec![0.0; wlen], vec![0.0; rows_len])))
        .collect();
    let with_rows = grad_rows.is_some();
    omp::parallel(threads, |t, n| {
        let (lo, hi) = omp::share(level.octets, t, n.min(threads));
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
        match level.cin {
            32 => octets_backward_cin::<32>(level, lo, hi, gw, gr),
            7 => octets_backward_cin::<7>(level, lo, hi, gw, gr),
            _ => octets_backward_cin::<0>(level, lo, hi, gw, gr),
        }
    }
}

/// [`octets_backward`] for `CIN` input channels (0: `level.cin`).
#[inline(always)]
fn octets_backward_cin<const CIN: usize>(
    level: &PooledLevel,
    lo: usize,
    hi: usize,
    gw: &mut [f32],
    gr: Option<&mut Vec<f32>>,
) {
    {
        let (cin, cout) = (if CIN == 0 { level.cin } else { CIN }, level.cout);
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
                let block = &level.blocks[o * BLOCK * cin..(o + 1) * BLOCK * cin];
                let mut used = [false; 8];
                for &c in &level.argmax[o * cout..(o + 1) * cout] {
                    used[c as usize & 7] = true;
                }
                for c in (0..8).filter(|&c| used[c]) {
                    let w = &mut windows[(i * 8 + c) * win..(i * 8 + c + 1) * win];
                    for (tap, &b) in WINDOW[c].iter().enumerate() {
                        w[tap * cin..(tap + 1) * cin]
                            .copy_from_slice(&block[b * cin..(b + 1) * cin]);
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
                let block_rows = &level.block_rows[o * BLOCK..(o + 1) * BLOCK];
                for (b, &r) in block_rows.iter().enumerate() {
                    if r == level.sentinel {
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
