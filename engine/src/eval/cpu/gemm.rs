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
    #[should_panic(expected = "lhs")]
    fn refuses_short_slices() {
        let mut dst = vec![0.0; 4];
        matmul(&mut dst, 2, Mat::dense(&[0.0; 3], 2, 2), Mat::dense(&[0.0; 4], 2, 2), false);
    }
}
