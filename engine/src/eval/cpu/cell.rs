//! The head's element-wise work for a block of samples: the attention weights written into the
//! LSTM's input rows, the LSTM cell update (four gate activations, the new cell and hidden state)
//! and the output logits. Written three times: plain
//! loops over [`super::math`] (any CPU; the compiler vectorizes them for the baseline's SSE2,
//! four lanes, keeps every division and cannot fuse multiply-adds); explicit AVX-512 with fused
//! multiply-adds and the division replaced by `rcp14` plus one Newton step (relative error about
//! 2^-28, below float32's rounding of the rational itself); and the same in AVX2 with FMA, eight
//! lanes, for the many servers without AVX-512 (`rcp` is good to 2^-12, so one Newton step
//! leaves about 2^-23). All compute the same functions; the widest the CPU has is taken.
#![allow(
    unsafe_code,
    reason = "the SIMD kernels use std::arch intrinsics behind a runtime feature check"
)]

use super::math::{sigmoid, tanh};

/// Shapes of one block's head state.
#[derive(Clone, Copy, Debug)]
pub struct CellShape {
    /// Samples in the block.
    pub n: usize,
    /// LSTM hidden size.
    pub hidden: usize,
    /// Width of a `[embedding | h]` row; `h` starts at column `embed`.
    pub row: usize,
    /// Columns before `h` in a row.
    pub embed: usize,
}

/// Whether the AVX-512 kernels run here.
fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the AVX2 kernels run here (AVX2 and FMA: every x86 server CPU since 2013-2015).
fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The attention's softmax finished and turned into the LSTM's input rows: for the `n` samples
/// and `cells` cells of `a` (`[cells][n]`: the exponentials, column `i` sample `i`'s) and the
/// reciprocals `inv` of each sample's sum, `xh[i * row + col + c] = a[c * n + i] * inv[i]`.
/// Normalising and transposing in one pass; with AVX-512 a 16 x 16 tile at a time in registers
/// (one product and one store per 16 values, where the plain loop stores each value alone), with
/// AVX2 an 8 x 8 one. The same products either way, so the same bits.
pub fn attention_rows(
    a: &[f32],
    inv: &[f32],
    (n, cells): (usize, usize),
    xh: &mut [f32],
    (row, col): (usize, usize),
) {
    assert!(a.len() >= cells * n && inv.len() >= n, "attention buffers too short");
    assert!(col + cells <= row && xh.len() >= n * row, "LSTM input rows too short");
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: the CPU has avx512f; the slices were checked to hold the extents above.
        unsafe { x86::attention_rows(a, inv, (n, cells), xh, (row, col)) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if avx2() {
        // SAFETY: the CPU has avx2; the slices were checked to hold the extents above.
        unsafe { x86::attention_rows_avx2(a, inv, (n, cells), xh, (row, col)) };
        return;
    }
    attention_rows_portable(a, inv, (0..n, 0..cells), n, xh, (row, col));
}

/// [`attention_rows`] for the samples `samples` and the cells `cells` (each cell's run in `a`
/// is `n` long), a tile of 16 samples at a time: a tile's rows stay in L1 while every cell's run
/// of the tile is read. The SIMD kernels leave it the cells and samples past their full tiles.
fn attention_rows_portable(
    a: &[f32],
    inv: &[f32],
    (samples, cells): (std::ops::Range<usize>, std::ops::Range<usize>),
    n: usize,
    xh: &mut [f32],
    (row, col): (usize, usize),
) {
    const TILE: usize = 16;
    for i0 in samples.clone().step_by(TILE) {
        let i1 = (i0 + TILE).min(samples.end);
        for c in cells.clone() {
            let run = &a[c * n + i0..c * n + i1];
            for (i, (&v, &t)) in run.iter().zip(&inv[i0..i1]).enumerate() {
                xh[(i0 + i) * row + col + c] = v * t;
            }
        }
    }
}

/// For every sample `i`: gates `g[i] = [i | f | g | o]` (each `hidden` wide) update the cell
/// `c[i]` and write the new `h` into `xh[i][embed..]`.
pub fn lstm_cell(gates: &[f32], cell: &mut [f32], xh: &mut [f32], s: CellShape) {
    let hid = s.hidden;
    assert!(gates.len() >= s.n * 4 * hid && cell.len() >= s.n * hid, "cell buffers too short");
    assert!(s.embed + hid <= s.row && xh.len() >= s.n * s.row, "[embedding | h] rows too short");
    #[cfg(target_arch = "x86_64")]
    if avx512() && hid.is_multiple_of(16) {
        // SAFETY: the CPU has avx512f; the slices were checked to hold the extents above.
        unsafe { x86::lstm_cell(gates, cell, xh, s) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if avx2() && hid.is_multiple_of(8) {
        // SAFETY: the CPU has avx2 and fma; the slices were checked to hold the extents above.
        unsafe { x86::lstm_cell_avx2(gates, cell, xh, s) };
        return;
    }
    lstm_cell_portable(gates, cell, xh, s);
}

fn lstm_cell_portable(gates: &[f32], cell: &mut [f32], xh: &mut [f32], s: CellShape) {
    let (hid, g4, w) = (s.hidden, 4 * s.hidden, s.row);
    for i in 0..s.n {
        let g = &gates[i * g4..(i + 1) * g4];
        let c = &mut cell[i * hid..(i + 1) * hid];
        let hrow = &mut xh[i * w + s.embed..i * w + s.embed + hid];
        let (gi, rest) = g.split_at(hid);
        let (gf, rest) = rest.split_at(hid);
        let (gg, go) = rest.split_at(hid);
        let lanes = c.iter_mut().zip(hrow.iter_mut()).zip(gi).zip(gf).zip(gg).zip(go);
        for (((((cj, hj), &i_in), &f_in), &g_in), &o_in) in lanes {
            let cn = sigmoid(f_in) * *cj + sigmoid(i_in) * tanh(g_in);
            *cj = cn;
            *hj = sigmoid(o_in) * tanh(cn);
        }
    }
}

/// `out[i * stride] = sigmoid(b2 + relu(hidden[i]) . w2)` for the `n` rows of `hidden`
/// (`w2.len()` wide): the head's output layer to a collision probability.
pub fn logits(hidden: &[f32], w2: &[f32], b2: f32, n: usize, out: &mut [f32], stride: usize) {
    let o = w2.len();
    assert!(hidden.len() >= n * o, "output rows too short");
    assert!(n == 0 || out.len() > (n - 1) * stride, "probabilities too short");
    #[cfg(target_arch = "x86_64")]
    if avx512() && o.is_multiple_of(16) {
        // SAFETY: the CPU has avx512f; extents checked above.
        unsafe { x86::logits(hidden, w2, b2, n, out, stride) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if avx2() && o.is_multiple_of(8) {
        // SAFETY: the CPU has avx2 and fma; extents checked above.
        unsafe { x86::logits_avx2(hidden, w2, b2, n, out, stride) };
        return;
    }
    logits_portable(hidden, w2, b2, n, out, stride);
}

fn logits_portable(hidden: &[f32], w2: &[f32], b2: f32, n: usize, out: &mut [f32], stride: usize) {
    let o = w2.len();
    for i in 0..n {
        let row = &hidden[i * o..(i + 1) * o];
        let mut logit = b2;
        for (v, wk) in row.iter().zip(w2) {
            logit += v.max(0.0) * wk;
        }
        out[i * stride] = sigmoid(logit);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::CellShape;

    /// Transposes the 16 x 16 tile `r` (`r[k]` lane `j` is element `(k, j)`) in place:
    /// afterwards `r[j]` lane `k` is that element. Four rounds of shuffles: 32-bit pairs,
    /// 64-bit pairs, then two of 128-bit lanes.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn transpose16(r: &mut [__m512; 16]) {
        let mut t = [_mm512_setzero_ps(); 16];
        for p in 0..8 {
            t[2 * p] = _mm512_unpacklo_ps(r[2 * p], r[2 * p + 1]);
            t[2 * p + 1] = _mm512_unpackhi_ps(r[2 * p], r[2 * p + 1]);
        }
        // u[4g + m], lane L: rows 4g..4g+4 of column 4L + m.
        let mut u = [_mm512_setzero_ps(); 16];
        for g in 0..4 {
            let (x0, x1) = (_mm512_castps_pd(t[4 * g]), _mm512_castps_pd(t[4 * g + 1]));
            let (y0, y1) = (_mm512_castps_pd(t[4 * g + 2]), _mm512_castps_pd(t[4 * g + 3]));
            u[4 * g] = _mm512_castpd_ps(_mm512_unpacklo_pd(x0, y0));
            u[4 * g + 1] = _mm512_castpd_ps(_mm512_unpackhi_pd(x0, y0));
            u[4 * g + 2] = _mm512_castpd_ps(_mm512_unpacklo_pd(x1, y1));
            u[4 * g + 3] = _mm512_castpd_ps(_mm512_unpackhi_pd(x1, y1));
        }
        for m in 0..4 {
            let a = _mm512_shuffle_f32x4::<0x88>(u[m], u[4 + m]);
            let b = _mm512_shuffle_f32x4::<0xdd>(u[m], u[4 + m]);
            let c = _mm512_shuffle_f32x4::<0x88>(u[8 + m], u[12 + m]);
            let d = _mm512_shuffle_f32x4::<0xdd>(u[8 + m], u[12 + m]);
            r[m] = _mm512_shuffle_f32x4::<0x88>(a, c);
            r[8 + m] = _mm512_shuffle_f32x4::<0xdd>(a, c);
            r[4 + m] = _mm512_shuffle_f32x4::<0x88>(b, d);
            r[12 + m] = _mm512_shuffle_f32x4::<0xdd>(b, d);
        }
    }

    /// # Safety
    /// avx512f present; extents as checked by [`super::attention_rows`].
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn attention_rows(
        a: &[f32],
        inv: &[f32],
        (n, cells): (usize, usize),
        xh: &mut [f32],
        (row, col): (usize, usize),
    ) {
        let (full_n, full_c) = (n - n % 16, cells - cells % 16);
        let mut r = [_mm512_setzero_ps(); 16];
        for i0 in (0..full_n).step_by(16) {
            // SAFETY: i0 + 16 <= n, and every cell's run holds n values.
            let t = unsafe { _mm512_loadu_ps(inv.as_ptr().add(i0)) };
            for c0 in (0..full_c).step_by(16) {
                for (k, v) in r.iter_mut().enumerate() {
                    // SAFETY: c0 + k < cells, i0 + 16 <= n.
                    *v = _mm512_mul_ps(
                        unsafe { _mm512_loadu_ps(a.as_ptr().add((c0 + k) * n + i0)) },
                        t,
                    );
                }
                transpose16(&mut r);
                for (j, v) in r.iter().enumerate() {
                    // SAFETY: sample i0 + j < n, and col + c0 + 16 <= col + cells <= row.
                    unsafe { _mm512_storeu_ps(xh.as_mut_ptr().add((i0 + j) * row + col + c0), *v) };
                }
            }
        }
        // The cells past the full tiles, then the samples past them.
        super::attention_rows_portable(a, inv, (0..full_n, full_c..cells), n, xh, (row, col));
        super::attention_rows_portable(a, inv, (full_n..n, 0..cells), n, xh, (row, col));
    }

    /// [`super::super::math::tanh`]'s rational, 16 lanes, with the division as `rcp14` and a
    /// Newton step. NaN propagates (`max`/`min` return their second operand on NaN).
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn tanh16(x: __m512) -> __m512 {
        let clamp = _mm512_set1_ps(7.905_311);
        let x = _mm512_min_ps(clamp, _mm512_max_ps(_mm512_sub_ps(_mm512_setzero_ps(), clamp), x));
        let x2 = _mm512_mul_ps(x, x);
        let c = _mm512_set1_ps;
        let p = _mm512_fmadd_ps(x2, c(-2.760_768_5e-16), c(2.000_188e-13));
        let p = _mm512_fmadd_ps(x2, p, c(-8.604_672e-11));
        let p = _mm512_fmadd_ps(x2, p, c(5.122_297e-8));
        let p = _mm512_fmadd_ps(x2, p, c(1.485_722_4e-5));
        let p = _mm512_fmadd_ps(x2, p, c(6.372_619_3e-4));
        let p = _mm512_fmadd_ps(x2, p, c(4.893_524_6e-3));
        let p = _mm512_mul_ps(x, p);
        let q = _mm512_fmadd_ps(x2, c(1.198_258_4e-6), c(1.185_347_1e-4));
        let q = _mm512_fmadd_ps(x2, q, c(2.268_434_6e-3));
        let q = _mm512_fmadd_ps(x2, q, c(4.893_525e-3));
        // q >= 4.89e-3 > 0: rcp14 is within 2^-14, one Newton step squares that.
        let r = _mm512_rcp14_ps(q);
        let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, c(2.0)));
        _mm512_mul_ps(p, r)
    }

    #[target_feature(enable = "avx512f")]
    #[inline]
    fn sigmoid16(x: __m512) -> __m512 {
        let half = _mm512_set1_ps(0.5);
        _mm512_fmadd_ps(half, tanh16(_mm512_mul_ps(half, x)), half)
    }

    /// # Safety
    /// avx512f present; extents as checked by [`super::lstm_cell`]; `hidden % 16 == 0`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn lstm_cell(gates: &[f32], cell: &mut [f32], xh: &mut [f32], s: CellShape) {
        let (hid, g4, w) = (s.hidden, 4 * s.hidden, s.row);
        for i in 0..s.n {
            let g = unsafe { gates.as_ptr().add(i * g4) };
            let c = unsafe { cell.as_mut_ptr().add(i * hid) };
            let h = unsafe { xh.as_mut_ptr().add(i * w + s.embed) };
            for j in (0..hid).step_by(16) {
                // SAFETY: j + 16 <= hid, so every load and store lies in sample i's rows.
                unsafe {
                    let ig = sigmoid16(_mm512_loadu_ps(g.add(j)));
                    let fg = sigmoid16(_mm512_loadu_ps(g.add(hid + j)));
                    let gv = tanh16(_mm512_loadu_ps(g.add(2 * hid + j)));
                    let og = sigmoid16(_mm512_loadu_ps(g.add(3 * hid + j)));
                    let cn = _mm512_fmadd_ps(fg, _mm512_loadu_ps(c.add(j)), _mm512_mul_ps(ig, gv));
                    _mm512_storeu_ps(c.add(j), cn);
                    _mm512_storeu_ps(h.add(j), _mm512_mul_ps(og, tanh16(cn)));
                }
            }
        }
    }

    /// # Safety
    /// avx512f present; extents as checked by [`super::logits`]; `w2.len() % 16 == 0`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn logits(
        hidden: &[f32],
        w2: &[f32],
        b2: f32,
        n: usize,
        out: &mut [f32],
        stride: usize,
    ) {
        let o = w2.len();
        let zero = _mm512_setzero_ps();
        for i in 0..n {
            let mut acc = zero;
            for j in (0..o).step_by(16) {
                // SAFETY: row i holds o values; j + 16 <= o.
                unsafe {
                    let v = _mm512_max_ps(_mm512_loadu_ps(hidden.as_ptr().add(i * o + j)), zero);
                    acc = _mm512_fmadd_ps(v, _mm512_loadu_ps(w2.as_ptr().add(j)), acc);
                }
            }
            let logit = b2 + _mm512_reduce_add_ps(acc);
            out[i * stride] = super::sigmoid(logit);
        }
    }

    /// [`transpose16`] for an 8 x 8 tile of eight-lane vectors: 32-bit pairs, then pairs of
    /// pairs, then the two 128-bit halves.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn transpose8(r: &mut [__m256; 8]) {
        let mut t = [_mm256_setzero_ps(); 8];
        for p in 0..4 {
            t[2 * p] = _mm256_unpacklo_ps(r[2 * p], r[2 * p + 1]);
            t[2 * p + 1] = _mm256_unpackhi_ps(r[2 * p], r[2 * p + 1]);
        }
        // u[4g + m], half L: rows 4g..4g+4 of column 4L + m.
        let mut u = [_mm256_setzero_ps(); 8];
        for g in 0..2 {
            u[4 * g] = _mm256_shuffle_ps::<0x44>(t[4 * g], t[4 * g + 2]);
            u[4 * g + 1] = _mm256_shuffle_ps::<0xee>(t[4 * g], t[4 * g + 2]);
            u[4 * g + 2] = _mm256_shuffle_ps::<0x44>(t[4 * g + 1], t[4 * g + 3]);
            u[4 * g + 3] = _mm256_shuffle_ps::<0xee>(t[4 * g + 1], t[4 * g + 3]);
        }
        for m in 0..4 {
            r[m] = _mm256_permute2f128_ps::<0x20>(u[m], u[4 + m]);
            r[4 + m] = _mm256_permute2f128_ps::<0x31>(u[m], u[4 + m]);
        }
    }

    /// # Safety
    /// avx2 present; extents as checked by [`super::attention_rows`].
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn attention_rows_avx2(
        a: &[f32],
        inv: &[f32],
        (n, cells): (usize, usize),
        xh: &mut [f32],
        (row, col): (usize, usize),
    ) {
        let (full_n, full_c) = (n - n % 8, cells - cells % 8);
        let mut r = [_mm256_setzero_ps(); 8];
        for i0 in (0..full_n).step_by(8) {
            // SAFETY: i0 + 8 <= n, and every cell's run holds n values.
            let t = unsafe { _mm256_loadu_ps(inv.as_ptr().add(i0)) };
            for c0 in (0..full_c).step_by(8) {
                for (k, v) in r.iter_mut().enumerate() {
                    // SAFETY: c0 + k < cells, i0 + 8 <= n.
                    *v = _mm256_mul_ps(
                        unsafe { _mm256_loadu_ps(a.as_ptr().add((c0 + k) * n + i0)) },
                        t,
                    );
                }
                transpose8(&mut r);
                for (j, v) in r.iter().enumerate() {
                    // SAFETY: sample i0 + j < n, and col + c0 + 8 <= col + cells <= row.
                    unsafe { _mm256_storeu_ps(xh.as_mut_ptr().add((i0 + j) * row + col + c0), *v) };
                }
            }
        }
        // The cells past the full tiles, then the samples past them.
        super::attention_rows_portable(a, inv, (0..full_n, full_c..cells), n, xh, (row, col));
        super::attention_rows_portable(a, inv, (full_n..n, 0..cells), n, xh, (row, col));
    }

    /// [`tanh16`] in eight lanes: `rcp` (2^-12) and a Newton step (about 2^-23).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn tanh8(x: __m256) -> __m256 {
        let c = _mm256_set1_ps;
        let x = _mm256_min_ps(c(7.905_311), _mm256_max_ps(c(-7.905_311), x));
        let x2 = _mm256_mul_ps(x, x);
        let p = _mm256_fmadd_ps(x2, c(-2.760_768_5e-16), c(2.000_188e-13));
        let p = _mm256_fmadd_ps(x2, p, c(-8.604_672e-11));
        let p = _mm256_fmadd_ps(x2, p, c(5.122_297e-8));
        let p = _mm256_fmadd_ps(x2, p, c(1.485_722_4e-5));
        let p = _mm256_fmadd_ps(x2, p, c(6.372_619_3e-4));
        let p = _mm256_fmadd_ps(x2, p, c(4.893_524_6e-3));
        let p = _mm256_mul_ps(x, p);
        let q = _mm256_fmadd_ps(x2, c(1.198_258_4e-6), c(1.185_347_1e-4));
        let q = _mm256_fmadd_ps(x2, q, c(2.268_434_6e-3));
        let q = _mm256_fmadd_ps(x2, q, c(4.893_525e-3));
        // q >= 4.89e-3 > 0, so rcp is finite and one Newton step is enough.
        let r = _mm256_rcp_ps(q);
        let r = _mm256_mul_ps(r, _mm256_fnmadd_ps(q, r, c(2.0)));
        _mm256_mul_ps(p, r)
    }

    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn sigmoid8(x: __m256) -> __m256 {
        let half = _mm256_set1_ps(0.5);
        _mm256_fmadd_ps(half, tanh8(_mm256_mul_ps(half, x)), half)
    }

    /// # Safety
    /// avx2 and fma present; extents as checked by [`super::lstm_cell`]; `hidden % 8 == 0`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn lstm_cell_avx2(
        gates: &[f32],
        cell: &mut [f32],
        xh: &mut [f32],
        s: CellShape,
    ) {
        let (hid, g4, w) = (s.hidden, 4 * s.hidden, s.row);
        for i in 0..s.n {
            let g = unsafe { gates.as_ptr().add(i * g4) };
            let c = unsafe { cell.as_mut_ptr().add(i * hid) };
            let h = unsafe { xh.as_mut_ptr().add(i * w + s.embed) };
            for j in (0..hid).step_by(8) {
                // SAFETY: j + 8 <= hid, so every load and store lies in sample i's rows.
                unsafe {
                    let ig = sigmoid8(_mm256_loadu_ps(g.add(j)));
                    let fg = sigmoid8(_mm256_loadu_ps(g.add(hid + j)));
                    let gv = tanh8(_mm256_loadu_ps(g.add(2 * hid + j)));
                    let og = sigmoid8(_mm256_loadu_ps(g.add(3 * hid + j)));
                    let cn = _mm256_fmadd_ps(fg, _mm256_loadu_ps(c.add(j)), _mm256_mul_ps(ig, gv));
                    _mm256_storeu_ps(c.add(j), cn);
                    _mm256_storeu_ps(h.add(j), _mm256_mul_ps(og, tanh8(cn)));
                }
            }
        }
    }

    /// # Safety
    /// avx2 and fma present; extents as checked by [`super::logits`]; `w2.len() % 8 == 0`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn logits_avx2(
        hidden: &[f32],
        w2: &[f32],
        b2: f32,
        n: usize,
        out: &mut [f32],
        stride: usize,
    ) {
        let o = w2.len();
        let zero = _mm256_setzero_ps();
        for i in 0..n {
            let mut acc = zero;
            for j in (0..o).step_by(8) {
                // SAFETY: row i holds o values; j + 8 <= o.
                unsafe {
                    let v = _mm256_max_ps(_mm256_loadu_ps(hidden.as_ptr().add(i * o + j)), zero);
                    acc = _mm256_fmadd_ps(v, _mm256_loadu_ps(w2.as_ptr().add(j)), acc);
                }
            }
            // Horizontal sum of the eight lanes.
            let quad = _mm_add_ps(_mm256_castps256_ps128(acc), _mm256_extractf128_ps(acc, 1));
            let pair = _mm_add_ps(quad, _mm_movehl_ps(quad, quad));
            let one = _mm_add_ss(pair, _mm_shuffle_ps(pair, pair, 1));
            out[i * stride] = super::sigmoid(b2 + _mm_cvtss_f32(one));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn worst(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max)
    }

    #[test]
    fn simd_and_portable_cells_agree() {
        let s = CellShape { n: 5, hidden: 32, row: 40, embed: 8 };
        let gates: Vec<f32> =
            (0..s.n * 4 * s.hidden).map(|i| (i as f32 * 0.173).sin() * 9.0).collect();
        let cell0: Vec<f32> = (0..s.n * s.hidden).map(|i| (i as f32 * 0.311).cos() * 2.0).collect();
        let (mut c1, mut c2) = (cell0.clone(), cell0.clone());
        let (mut x1, mut x2) = (vec![7.0f32; s.n * s.row], vec![7.0f32; s.n * s.row]);
        lstm_cell(&gates, &mut c1, &mut x1, s);
        lstm_cell_portable(&gates, &mut c2, &mut x2, s);
        assert!(worst(&c1, &c2) < 1e-6, "cells differ by {}", worst(&c1, &c2));
        assert!(worst(&x1, &x2) < 1e-6, "hidden states differ by {}", worst(&x1, &x2));
        for i in 0..s.n {
            assert!(x1[i * s.row..i * s.row + s.embed].iter().all(|&v| v == 7.0), "embedding kept");
        }
        // The AVX2 kernel too where this CPU has it (the dispatch above takes AVX-512 first).
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            let (mut c3, mut x3) = (cell0, vec![7.0f32; s.n * s.row]);
            // SAFETY: the CPU has avx2 and fma; the buffers hold the extents lstm_cell checks.
            unsafe { x86::lstm_cell_avx2(&gates, &mut c3, &mut x3, s) };
            assert!(worst(&c3, &c2) < 1e-6, "AVX2 cells differ by {}", worst(&c3, &c2));
            assert!(worst(&x3, &x2) < 1e-6, "AVX2 hidden states differ by {}", worst(&x3, &x2));
            assert!(x3[..s.embed].iter().all(|&v| v == 7.0), "embedding kept");
        }
    }

    #[test]
    fn attention_rows_normalise_and_transpose() {
        // Sizes off the 16 x 16 tiles on both sides, as the served model's 50 cells are.
        for (n, cells) in [(37, 50), (16, 16), (128, 50), (5, 3)] {
            let (row, col) = (cells + 11, 7);
            let a: Vec<f32> = (0..cells * n).map(|i| (i as f32 * 0.37).sin().abs() + 0.1).collect();
            let inv: Vec<f32> = (0..n).map(|i| 1.0 / (1.0 + i as f32)).collect();
            let want = |i: usize, c: usize| {
                if (col..col + cells).contains(&c) { a[(c - col) * n + i] * inv[i] } else { -1.0 }
            };
            let check = |got: &[f32], kernel: &str| {
                for i in 0..n {
                    for c in 0..row {
                        let (g, w) = (got[i * row + c], want(i, c));
                        assert_eq!(
                            g.to_bits(),
                            w.to_bits(),
                            "{kernel}, n {n} cells {cells}: ({i}, {c})"
                        );
                    }
                }
            };
            let mut out = vec![-1.0f32; n * row];
            attention_rows(&a, &inv, (n, cells), &mut out, (row, col));
            check(&out, "dispatched");
            let mut out = vec![-1.0f32; n * row];
            attention_rows_portable(&a, &inv, (0..n, 0..cells), n, &mut out, (row, col));
            check(&out, "portable");
            // The AVX2 kernel too where this CPU has it (the dispatch above takes AVX-512 first).
            #[cfg(target_arch = "x86_64")]
            if avx2() {
                let mut out = vec![-1.0f32; n * row];
                // SAFETY: the CPU has avx2; the buffers hold the extents attention_rows checks.
                unsafe { x86::attention_rows_avx2(&a, &inv, (n, cells), &mut out, (row, col)) };
                check(&out, "AVX2");
            }
        }
    }

    #[test]
    fn logits_match_the_formula() {
        let (n, o) = (3, 32);
        let hidden: Vec<f32> = (0..n * o).map(|i| (i as f32 * 0.41).sin()).collect();
        let w2: Vec<f32> = (0..o).map(|i| (i as f32 * 0.7).cos()).collect();
        let mut out = vec![0.0f32; 2 * n];
        logits(&hidden, &w2, 0.3, n, &mut out, 2);
        for i in 0..n {
            let logit: f32 = 0.3
                + hidden[i * o..(i + 1) * o]
                    .iter()
                    .zip(&w2)
                    .map(|(v, w)| v.max(0.0) * w)
                    .sum::<f32>();
            assert!((out[2 * i] - sigmoid(logit)).abs() < 1e-6);
            assert_eq!(out[2 * i + 1], 0.0);
        }
        let mut portable = vec![0.0f32; 2 * n];
        logits_portable(&hidden, &w2, 0.3, n, &mut portable, 2);
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            let mut wide = vec![0.0f32; 2 * n];
            // SAFETY: the CPU has avx2 and fma; o = 32 is a multiple of 8.
            unsafe { x86::logits_avx2(&hidden, &w2, 0.3, n, &mut wide, 2) };
            assert!(worst(&wide, &portable) < 1e-6, "AVX2 logits differ");
        }
    }
}
