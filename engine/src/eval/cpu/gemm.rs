//! Row-major matrix products on top of the `gemm` crate (runtime-dispatched AVX-512/AVX2/FMA
//! micro-kernels). `gemm` takes raw pointers and strides; this module is the only place that
//! calls it, and checks every extent against the slices first, so the rest of the evaluator is
//! safe code.
#![allow(unsafe_code, reason = "the gemm crate's entry point is an unsafe fn over raw pointers")]

/// A row-major view: `rows x cols` starting at `data[0]`, rows `stride` apart.
#[derive(Clone, Copy, Debug)]
pub struct Mat<'a> {
    /// Elements.
    pub data: &'a [f32],
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Distance between row starts.
    pub stride: usize,
}

impl<'a> Mat<'a> {
    /// A dense `rows x cols` matrix.
    pub fn dense(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows, cols, stride: cols }
    }

    /// Panics unless every element of the view lies inside `data`.
    pub(crate) fn check(&self, what: &str) {
        assert!(
            self.cols <= self.stride,
            "{what}: {} columns exceed stride {}",
            self.cols,
            self.stride
        );
        if self.rows > 0 {
            let need = (self.rows - 1) * self.stride + self.cols;
            assert!(self.data.len() >= need, "{what}: {} elements, need {need}", self.data.len());
        }
    }
}

/// A view with both strides: element `(r, c)` at `data[r * row_stride + c * col_stride]`, so a
/// transposed matrix is a view too.
#[derive(Clone, Copy, Debug)]
pub struct Strided<'a> {
    /// Elements.
    pub data: &'a [f32],
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Distance between rows.
    pub row_stride: usize,
    /// Distance between columns.
    pub col_stride: usize,
}

impl<'a> Strided<'a> {
    /// The transpose of the dense `rows x cols` matrix in `data`: a `cols x rows` view.
    pub fn transposed(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows: cols, cols: rows, row_stride: 1, col_stride: cols }
    }

    /// A row-major view as a strided one.
    pub fn of(m: Mat<'a>) -> Self {
        Self { data: m.data, rows: m.rows, cols: m.cols, row_stride: m.stride, col_stride: 1 }
    }

    /// The index one past the view's last element (0 when it is empty).
    fn extent(&self) -> usize {
        if self.rows == 0 || self.cols == 0 {
            0
        } else {
            (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride + 1
        }
    }

    /// Panics unless every element of the view lies inside `data`.
    fn check(&self, what: &str) {
        let need = self.extent();
        assert!(self.data.len() >= need, "{what}: {} elements, need {need}", self.data.len());
    }
}

/// `dst (row stride dst_rs, column stride dst_cs) = (accumulate ? dst : 0) + lhs * rhs` for views
/// of any strides (transposed ones included), single-threaded.
///
/// # Panics
/// If an extent does not fit its slice or the inner dimensions differ: a bug in the caller.
pub fn matmul_strided(
    dst: &mut [f32],
    (dst_rs, dst_cs): (usize, usize),
    lhs: Strided<'_>,
    rhs: Strided<'_>,
    accumulate: bool,
) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert_eq!(rhs.rows, k, "inner dimensions differ");
    lhs.check("lhs");
    rhs.check("rhs");
    let out = Strided { data: dst, rows: m, cols: n, row_stride: dst_rs, col_stride: dst_cs };
    out.check("dst");
    assert!(k > 0, "an empty inner dimension");
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: every element touched, (r, c) at r * row_stride + c * col_stride with r < rows and
    // c < cols, lies inside its slice (checked above); dst is borrowed mutably and cannot alias
    // lhs or rhs.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_cs as isize,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `dst[m x n] (row stride dst_stride) = (accumulate ? dst : 0) + lhs[m x k] * rhs[k x n]`,
/// single-threaded (callers parallelize over blocks of samples).
///
/// # Panics
/// If an extent does not fit its slice: a bug in the caller, never caused by input data.
pub fn matmul(dst: &mut [f32], dst_stride: usize, lhs: Mat<'_>, rhs: Mat<'_>, accumulate: bool) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert_eq!(rhs.rows, k, "inner dimensions differ");
    lhs.check("lhs");
    rhs.check("rhs");
    Mat { data: dst, rows: m, cols: n, stride: dst_stride }.check("dst");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_stride..r * dst_stride + n].fill(0.0);
            }
        }
        return;
    }
    // SAFETY: every element touched, (r, c) with r < rows and c < cols at r * stride + c, lies
    // inside its slice (checked above); dst is borrowed mutably and cannot alias lhs or rhs.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_stride as isize,
            accumulate,
            lhs.data.as_ptr(),
            1,
            lhs.stride as isize,
            rhs.data.as_ptr(),
            1,
            rhs.stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_naive_product_with_strides() {
        let (m, k, n) = (5, 7, 3);
        let lhs: Vec<f32> = (0..m * 9).map(|i| (i as f32 * 0.37).sin()).collect();
        let rhs: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut dst = vec![1.0f32; m * 4];
        matmul(
            &mut dst,
            4,
            Mat { data: &lhs[2..], rows: m, cols: k, stride: 9 },
            Mat::dense(&rhs, k, n),
            true,
        );
        for r in 0..m {
            for c in 0..n {
                let mut want = 1.0f32;
                for i in 0..k {
                    want += lhs[2 + r * 9 + i] * rhs[i * n + c];
                }
                assert!(
                    (dst[r * 4 + c] - want).abs() < 1e-5,
                    "({r},{c}) {} vs {want}",
                    dst[r * 4 + c]
                );
            }
            assert_eq!(dst[r * 4 + 3], 1.0, "padding column untouched");
        }
    }

    #[test]
    fn strided_views_multiply_transposed_operands() {
        let (m, k, n) = (6, 5, 4);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.3).sin()).collect(); // [m][k]
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect(); // [k][m]
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.7).cos()).collect(); // [k][n]
        let mut want = vec![0.0f32; m * n];
        matmul(&mut want, n, Mat::dense(&a, m, k), Mat::dense(&b, k, n), false);
        // A from its transpose's storage, into a row-major destination.
        let mut got = vec![0.0f32; m * n];
        matmul_strided(
            &mut got,
            (n, 1),
            Strided::transposed(&at, k, m),
            Strided::of(Mat::dense(&b, k, n)),
            false,
        );
        // The product written transposed (dst column-major).
        let mut got_t = vec![0.0f32; n * m];
        matmul_strided(
            &mut got_t,
            (1, m),
            Strided::of(Mat::dense(&a, m, k)),
            Strided::of(Mat::dense(&b, k, n)),
            false,
        );
        for r in 0..m {
            for c in 0..n {
                assert!((got[r * n + c] - want[r * n + c]).abs() < 1e-5);
                assert!((got_t[c * m + r] - want[r * n + c]).abs() < 1e-5);
            }
        }
    }

    #[test]
    #[should_panic(expected = "lhs")]
    fn refuses_short_slices() {
        let mut dst = vec![0.0; 4];
        matmul(&mut dst, 2, Mat::dense(&[0.0; 3], 2, 2), Mat::dense(&[0.0; 4], 2, 2), false);
    }
}
