//! The ensemble's arithmetic: dense layers over `gemm` and `matrixmultiply` GEMMs (strided, so every
//! transpose is free), a register-tiled inference path that gives each row the same bits alone or
//! in a batch, forward and backward passes of one head, and a vectorised sum of squares.

use super::{dims_h, HeadParams, NetConfig, LAYERS, OBS_MAX};

/// `q += scale * prior(x)` for inference (a no-op without a prior).
pub(super) fn add_prior(q: &mut [f32], prior: Option<&HeadParams>, cfg: &NetConfig, x: &[f32], n: usize) {
    if let Some(p) = prior {
        let pd = dims_h(cfg, cfg.prior_hidden);
        let out = infer_rows(p, &pd, &cfg.input_affine, x, n);
        for (qv, pv) in q.iter_mut().zip(out) {
            *qv += cfg.prior_scale * pv;
        }
    }
}

/// `z + x·w`, fused where the CPU has FMA. Both inference kernels below accumulate through this one
/// function, in input order, which is what makes them agree bit for bit.
#[inline(always)]
fn madd(x: f32, w: f32, z: f32) -> f32 {
    if cfg!(target_feature = "fma") {
        x.mul_add(w, z)
    } else {
        z + x * w
    }
}

/// `z[r, cols] += x[r, :] · w[:, cols]` for one row, skipping zero inputs (the matrix-vector case:
/// about half the hidden units are off after ReLU, and their weight rows need not be read).
#[inline(always)]
fn row_axpy(x: &[f32], w: &[f32], o: usize, cols: std::ops::Range<usize>, z: &mut [f32]) {
    for (k, &xi) in x.iter().enumerate() {
        if xi == 0.0 {
            continue;
        }
        let wrow = &w[k * o + cols.start..k * o + cols.end];
        for (zv, &wv) in z[cols.clone()].iter_mut().zip(wrow) {
            *zv = madd(xi, wv, *zv);
        }
    }
}

/// `R` rows from `r0` times the weight columns `j0..j0 + C`, accumulated in registers.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn tile<const R: usize, const C: usize>(x: &[f32], r0: usize, i: usize, w: &[f32], o: usize, j0: usize, z: &mut [f32]) {
    let mut acc = [[0f32; C]; R];
    // The tile's rows of x and its strip of w, sliced once so the loop below runs without bounds
    // checks (they were a third of its instructions).
    let rows: [&[f32]; R] = std::array::from_fn(|m| &x[(r0 + m) * i..(r0 + m + 1) * i]);
    let strip = &w[j0..(i - 1) * o + j0 + C];
    for k in 0..i {
        let wk: &[f32; C] = strip[k * o..k * o + C].try_into().expect("tile width");
        for (accm, row) in acc.iter_mut().zip(&rows) {
            let xv = row[k];
            for (a, &wv) in accm.iter_mut().zip(wk) {
                *a = madd(xv, wv, *a);
            }
        }
    }
    for (m, accm) in acc.iter().enumerate() {
        z[(r0 + m) * o + j0..(r0 + m) * o + j0 + C].copy_from_slice(accm);
    }
}

/// One layer's product `z[r, o] = x[r, i] · w[i, o]` for inference, in register tiles of up to `R`
/// rows × `C` outputs; a lone row and the columns past the last full tile go through [`row_axpy`].
/// Every output is accumulated through [`madd`] over the inputs in order, and skipping a zero input
/// is exact (`z + 0·w = z` for the finite, never negative-zero sums here), so every path, and every
/// vector width, gives the same bits: a row's result does not depend on which rows share its batch.
#[inline(always)]
fn layer_tiled<const R: usize, const C: usize>(x: &[f32], r: usize, i: usize, w: &[f32], o: usize, z: &mut [f32]) {
    if r == 1 {
        return row_axpy(x, w, o, 0..o, z);
    }
    let full_cols = o - o % C;
    // Column strips outside, row blocks inside: a strip of weights (i × C floats) stays in L1
    // while every row block passes over it.
    for j0 in (0..full_cols).step_by(C) {
        let mut r0 = 0;
        while r0 < r {
            let rows = (r - r0).min(R);
            match rows {
                8.. => tile::<8, C>(x, r0, i, w, o, j0, z),
                7 => tile::<7, C>(x, r0, i, w, o, j0, z),
                6 => tile::<6, C>(x, r0, i, w, o, j0, z),
                5 => tile::<5, C>(x, r0, i, w, o, j0, z),
                4 => tile::<4, C>(x, r0, i, w, o, j0, z),
                3 => tile::<3, C>(x, r0, i, w, o, j0, z),
                2 => tile::<2, C>(x, r0, i, w, o, j0, z),
                _ => row_axpy(&x[r0 * i..(r0 + 1) * i], w, o, j0..j0 + C, &mut z[r0 * o..(r0 + 1) * o]),
            }
            r0 += rows.min(8);
        }
    }
    if full_cols < o {
        for m in 0..r {
            row_axpy(&x[m * i..(m + 1) * i], w, o, full_cols..o, &mut z[m * o..(m + 1) * o]);
        }
    }
}

/// [`layer_tiled`] for AVX-512: 32 registers hold 8 rows × 32 outputs.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn layer_avx512(x: &[f32], r: usize, i: usize, w: &[f32], o: usize, z: &mut [f32]) {
    layer_tiled::<8, 32>(x, r, i, w, o, z)
}

/// One inference layer on the widest vectors this CPU has (the build targets AVX2; AVX-512 is
/// picked at run time). FMA rounds the same at every width, so the choice never changes a result.
fn infer_layer(x: &[f32], r: usize, i: usize, w: &[f32], o: usize, z: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if cfg!(target_feature = "fma") && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        return unsafe { layer_avx512(x, r, i, w, o, z) };
    }
    // 6 rows × 16 outputs = 12 AVX accumulators, which with two weight vectors and a broadcast
    // still fit the 16 registers.
    layer_tiled::<6, 16>(x, r, i, w, o, z)
}

/// Inference forward pass of one head on `n` rows of `x`, returning `[n, A]` Q-values; a row's
/// values are bit for bit the same alone or in a batch (see [`infer_layer`]), so an evaluation that
/// steps many episodes in lockstep decides exactly as one episode at a time would. (Training uses
/// the GEMM path of [`head_forward`], whose summation order depends on its blocking.)
pub(super) fn infer_rows(
    p: &HeadParams,
    d: &[(usize, usize); LAYERS],
    affine: &[[f32; 2]; OBS_MAX],
    x: &[f32],
    n: usize,
) -> Vec<f32> {
    let mut cur = Vec::new();
    map_input(affine, x, n, d[0].0, &mut cur);
    let mut nxt = Vec::new();
    for (l, &(i, o)) in d.iter().enumerate() {
        nxt.clear();
        nxt.resize(n * o, 0f32);
        infer_layer(&cur, n, i, &p.w[l], o, &mut nxt);
        bias_relu(&mut nxt, &p.b[l], l + 1 < LAYERS);
        std::mem::swap(&mut cur, &mut nxt);
    }
    cur
}

/// The fixed input map `a·x + b` of every observation number, into `out`.
fn map_input(affine: &[[f32; 2]; OBS_MAX], x: &[f32], n: usize, d0: usize, out: &mut Vec<f32>) {
    out.clear();
    out.extend(x[..n * d0].iter().enumerate().map(|(k, &v)| {
        let [a, b] = affine[k % d0];
        a * v + b
    }));
}

/// Add the bias to every row of `z`, then ReLU for hidden layers (a select, so it vectorises).
fn bias_relu(z: &mut [f32], bias: &[f32], relu: bool) {
    for row in z.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            let t = *v + b;
            *v = if relu && t < 0.0 { 0.0 } else { t };
        }
    }
}

/// `c[m×n] = a[m×k]·b[k×n]`, with explicit strides so transposes cost nothing.
///
/// Every output is one FMA chain over `k` in order, from zero, whichever library computes it
/// (`gemm_is_one_fma_chain_per_output`, for depths up to 256 as the networks have), so the choice
/// below changes no bit. The products with a row-major `a` (forward passes and `dX`) go to the
/// `gemm` crate, which on the learner's small row counts packs less than `matrixmultiply`
/// (`learner bench` 1.04–1.18×, a distributed run's training about 6% shorter: docs/experiments.md,
/// session 21), except where it would take its dot-product paths, which sum in another order: `b`
/// read transposed with one row, or with at most 256 outputs. `gemm` runs its AVX-512 kernels
/// where the CPU has them (the `x86-v4` feature; session 23: `learner bench` median 1.36× on an
/// AVX-512 Xeon). The weight gradient (`a` read transposed) stays on `matrixmultiply`: routed to
/// `gemm`, the test fails at `dW (1×19)ᵀ·1×256` and `(2×19)ᵀ·2×256`, which `gemm` sums on its
/// depth ≤ 2 path; at larger depths it gave the same bits but no clear gain (session 24).
#[allow(clippy::too_many_arguments)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: usize,
    csa: usize,
    b: &[f32],
    rsb: usize,
    csb: usize,
    c: &mut [f32],
) {
    debug_assert!(c.len() >= m * n);
    if csa == 1 && (csb == 1 || (m > 1 && m * n > 256)) {
        // SAFETY: as below; this computes c = 0·c + 1·a·b without reading c.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                csa as isize,
                rsa as isize,
                b.as_ptr(),
                csb as isize,
                rsb as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        }
        return;
    }
    // SAFETY: the slices cover every element the strides address (checked by the callers' shapes),
    // and `c` does not alias `a` or `b`.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa as isize,
            csa as isize,
            b.as_ptr(),
            rsb as isize,
            csb as isize,
            0.0,
            c.as_mut_ptr(),
            n as isize,
            1,
        )
    }
}

/// Training forward pass of one head on `n` rows of `x`; `acts[l]` receives layer l's input (for backward),
/// the returned buffer holds the `[n, A]` Q-values.
pub(super) fn head_forward(
    p: &HeadParams,
    d: &[(usize, usize); LAYERS],
    affine: &[[f32; 2]; OBS_MAX],
    x: &[f32],
    n: usize,
    acts: &mut [Vec<f32>; LAYERS],
) -> Vec<f32> {
    map_input(affine, x, n, d[0].0, &mut acts[0]);
    let mut out = Vec::new();
    for l in 0..LAYERS {
        let (i, o) = d[l];
        // The layer's buffer from the last pass, resized (the GEMM overwrites it: β = 0): zeroing
        // and allocating it anew cost a few percent of an update.
        let mut z = if l + 1 < LAYERS {
            std::mem::take(&mut acts[l + 1])
        } else {
            Vec::new()
        };
        z.resize(n * o, 0.0);
        gemm(n, i, o, &acts[l], i, 1, &p.w[l], o, 1, &mut z);
        bias_relu(&mut z, &p.b[l], l + 1 < LAYERS);
        if l + 1 < LAYERS {
            acts[l + 1] = z;
        } else {
            out = z;
        }
    }
    out
}

/// Gradients of one head given dL/dQ `g: [n, A]` and the stored layer inputs.
pub(super) fn head_backward(
    p: &HeadParams,
    d: &[(usize, usize); LAYERS],
    acts: &[Vec<f32>; LAYERS],
    mut g: Vec<f32>,
    n: usize,
    grads: &mut HeadParams,
) {
    // The input gradient's buffer, reused from layer to layer (the GEMM overwrites it: β = 0).
    let mut spare = Vec::new();
    for l in (0..LAYERS).rev() {
        let (i, o) = d[l];
        // dW = acts[l]^T · g  ([i, n] · [n, o]); acts[l] is [n, i] row-major, read transposed.
        gemm(i, n, o, &acts[l], 1, i, &g, o, 1, &mut grads.w[l]);
        let gb = &mut grads.b[l];
        gb.iter_mut().for_each(|v| *v = 0.0);
        for row in g.chunks_exact(o) {
            for (acc, v) in gb.iter_mut().zip(row) {
                *acc += v;
            }
        }
        if l > 0 {
            // dX = g · W^T ([n, o] · [o, i]); W is [i, o] row-major, read transposed. Then ReLU mask.
            let mut gx = std::mem::take(&mut spare);
            gx.resize(n * i, 0.0);
            gemm(n, o, i, &g, o, 1, &p.w[l], 1, o, &mut gx);
            // A select, not a conditional store, so the loop vectorises (the branch mispredicted
            // about half the time: which units are off is data).
            for (v, a) in gx.iter_mut().zip(&acts[l]) {
                *v = if *a <= 0.0 { 0.0 } else { *v };
            }
            spare = std::mem::replace(&mut g, gx);
        }
    }
}

/// Σ v² over `v`, in 16 interleaved f32 lanes (vectorised; a single running f64 sum is a chain of
/// dependent adds and cost about a tenth of an update), the lanes added in f64. Deterministic: the
/// order depends only on the length.
pub(super) fn sum_sq(v: &[f32]) -> f64 {
    let mut lanes = [0f32; 16];
    let mut chunks = v.chunks_exact(16);
    for c in &mut chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *l += x * x;
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|&x| (x as f64) * (x as f64)).sum();
    lanes.iter().map(|&l| l as f64).sum::<f64>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The reference `c[r, j] = Σ_p a(r, p)·b(p, j)`: each output one `mul_add` chain over `p` in
    /// order, from zero.
    fn chain(
        m: usize,
        k: usize,
        n: usize,
        a: impl Fn(usize, usize) -> f32,
        b: impl Fn(usize, usize) -> f32,
    ) -> Vec<f32> {
        let mut c = vec![0f32; m * n];
        for r in 0..m {
            for j in 0..n {
                c[r * n + j] = (0..k).fold(0f32, |z, p| a(r, p).mul_add(b(p, j), z));
            }
        }
        c
    }

    /// The three products of a pass (forward `x·W`, `dX = g·Wᵀ`, `dW = xᵀ·g`) give the reference's
    /// bits at every layer shape of the default network and of a small one, from no row and one row
    /// up, with the zeros ReLU leaves in the inputs: which library computes a product changes no
    /// result.
    #[test]
    fn gemm_is_one_fma_chain_per_output() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let rows = [
            0usize, 1, 2, 3, 4, 5, 7, 8, 9, 15, 16, 17, 31, 33, 40, 51, 64, 65, 90, 128, 129, 256,
        ];
        let layers = [(19usize, 256usize), (256, 256), (256, 8), (16, 64), (64, 64), (64, 8)];
        let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
        for &(i, o) in &layers {
            let w: Vec<f32> = (0..i * o).map(|_| rng.gen_range(-0.5..0.5)).collect();
            for &m in &rows {
                let x: Vec<f32> = (0..m * i).map(|_| rng.gen_range(-1f32..1.0).max(0.0)).collect();
                let g: Vec<f32> = (0..m * o).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let mut c = vec![f32::NAN; m * o];
                gemm(m, i, o, &x, i, 1, &w, o, 1, &mut c);
                let want = chain(m, i, o, |r, p| x[r * i + p], |p, j| w[p * o + j]);
                assert_eq!(bits(&c), bits(&want), "forward {m}×{i}·{i}×{o}");
                let mut c = vec![f32::NAN; m * i];
                gemm(m, o, i, &g, o, 1, &w, 1, o, &mut c);
                let want = chain(m, o, i, |r, p| g[r * o + p], |p, j| w[j * o + p]);
                assert_eq!(bits(&c), bits(&want), "dX {m}×{o}·({i}×{o})ᵀ");
                let mut c = vec![f32::NAN; i * o];
                gemm(i, m, o, &x, 1, i, &g, o, 1, &mut c);
                let want = chain(i, m, o, |r, p| x[p * i + r], |p, j| g[p * o + j]);
                assert_eq!(bits(&c), bits(&want), "dW ({m}×{i})ᵀ·{m}×{o}");
            }
        }
    }
}
