//! bf16 matrix products for the perception head: weights rounded to bfloat16 and packed once
//! (at evaluator construction), activations rounded per call, products accumulated in float32.
//!
//! Three kernels compute the same sums ([`Kernel`], chosen once per process):
//! - **AMX** (`amx_bf16`, Sapphire Rapids and later, Linux): 16 x 16 tiles of float32 sums,
//!   `tdpbf16ps` multiplying a 16 x 32 bf16 tile by a 32 x 16 one per instruction. Written in
//!   inline assembly (the AMX intrinsics are not stable Rust); the process asks the kernel for
//!   the tile state once (`arch_prctl(ARCH_REQ_XCOMP_PERM)`).
//! - **AVX-512 BF16** (`avx512_bf16`): a register-tiled `vdpbf16ps` kernel, 32 bf16 products
//!   into 16 sums per instruction. On Sapphire Rapids this instruction issues at half the rate
//!   of a float32 FMA (measured: 1.5 against 6.5 G instructions/s on one core), so it is no
//!   faster than float32 there; it is for CPUs with bf16 but without AMX.
//! - **portable**: one scalar at a time, for tests and for CPUs without either (the evaluator
//!   does not offer bf16 there, see [`available`]).
//!
//! Packed layout ([`PackedBf16`]): the `[k][n]` weight matrix in panels of 16 columns; within a
//! panel, rows in pairs, each pair one `u32` per column holding row `2p` in its low half and row
//! `2p + 1` in its high half — the operand `vdpbf16ps` takes and AMX's "VNNI" layout of a
//! right-hand tile, so both kernels load a panel row with one 64-byte load. Pairs are padded to
//! a multiple of 16 (one AMX tile's depth); padding rows and columns past `n` are zeros.
#![allow(
    unsafe_code,
    reason = "the AVX-512 BF16 kernel uses std::arch intrinsics behind a runtime feature check"
)]

use super::gemm::Mat;

/// Columns per panel (one 512-bit vector of float32 sums).
const LANES: usize = 16;

/// `x` rounded to the nearest bfloat16 (ties to even), as its 16 bits; NaN stays NaN.
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) as u16) | 0x0040;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

/// The float32 value of bfloat16 bits.
#[inline(always)]
pub fn from_bf16(b: u16) -> f32 {
    f32::from_bits(u32::from(b) << 16)
}

/// Two values as one `u32` bf16 pair (`lo` in the low half).
#[inline(always)]
fn pair(lo: f32, hi: f32) -> u32 {
    u32::from(to_bf16(lo)) | (u32::from(to_bf16(hi)) << 16)
}

/// Pair rows per AMX tile (32 bf16 of depth).
const TILE_PAIRS: usize = 16;

/// Which code computes the products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// Scalar loops (tests; CPUs without bf16 instructions).
    Portable,
    /// `vdpbf16ps` (AVX-512 BF16).
    Avx512,
    /// AMX tiles.
    Amx,
}

impl Kernel {
    /// `portable`, `avx512-bf16` or `amx`.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Portable => "portable",
            Kernel::Avx512 => "avx512-bf16",
            Kernel::Amx => "amx",
        }
    }
}

/// The fastest kernel this CPU (and OS) runs, detected once. `HINT_BF16_KERNEL=avx512-bf16`
/// (or `portable`) picks a slower one that the CPU also runs, for comparing kernels; a kernel
/// the CPU lacks is never taken.
pub fn kernel() -> Kernel {
    static KERNEL: std::sync::OnceLock<Kernel> = std::sync::OnceLock::new();
    *KERNEL.get_or_init(|| {
        let best = detect();
        match std::env::var("HINT_BF16_KERNEL").as_deref() {
            Ok("portable") => Kernel::Portable,
            Ok("avx512-bf16") if best != Kernel::Portable => Kernel::Avx512,
            _ => best,
        }
    })
}

fn detect() -> Kernel {
    #[cfg(target_arch = "x86_64")]
    {
        let bf16 = std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512bf16");
        if bf16 && x86::amx_usable() {
            return Kernel::Amx;
        }
        if bf16 {
            return Kernel::Avx512;
        }
    }
    Kernel::Portable
}

/// Whether this CPU has a bf16 kernel (AMX or AVX-512 BF16).
pub fn available() -> bool {
    kernel() != Kernel::Portable
}

/// Whether bf16 plans are faster than float32 ones on this CPU, as measured (`hint-bench plan
/// --precision fp32|bf16`, docs/RESULTS.md section 5): with AMX, and with `vdpbf16ps` on AMD's
/// cores (Zen 4 and later: a 2-vCPU EPYC planned 1.17x faster in bf16, paired runs), but not
/// with `vdpbf16ps` on Intel's (Sapphire Rapids issues it at a quarter of the float32 FMA rate).
pub fn faster_than_fp32() -> bool {
    match kernel() {
        Kernel::Amx => true,
        Kernel::Avx512 => cpu_vendor_is_amd(),
        Kernel::Portable => false,
    }
}

/// Whether the CPU is AMD's (`vendor_id` in `/proc/cpuinfo`; false where it cannot be read).
fn cpu_vendor_is_amd() -> bool {
    static AMD: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AMD.get_or_init(|| {
        std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| {
            s.lines()
                .find(|l| l.starts_with("vendor_id"))
                .is_some_and(|l| l.contains("AuthenticAMD"))
        })
    })
}

/// A `[rows][cols]` float32 weight matrix rounded to bf16 and packed for the kernel (layout in
/// the module docs).
#[derive(Clone, Debug)]
pub struct PackedBf16 {
    /// Shared by [`PackedBf16::prefix`]es.
    data: std::sync::Arc<[u32]>,
    rows: usize,
    cols: usize,
    /// Pairs holding rows (`ceil(rows / 2)`).
    pairs: usize,
    /// Pairs per panel with padding (a multiple of [`TILE_PAIRS`]).
    stride: usize,
}

impl PackedBf16 {
    /// Packs the row-major `w` of `rows x cols`.
    ///
    /// # Panics
    /// If `w` is not `rows * cols` long (a bug in the caller).
    pub fn pack(w: &[f32], rows: usize, cols: usize) -> Self {
        assert_eq!(w.len(), rows * cols, "weight matrix is not {rows} x {cols}");
        let pairs = rows.div_ceil(2);
        let stride = pairs.div_ceil(TILE_PAIRS).max(1) * TILE_PAIRS;
        let panels = cols.div_ceil(LANES);
        let mut data = vec![0u32; panels * stride * LANES];
        // Row pair by row pair, a panel's run of columns at a time: contiguous on both sides.
        let zeros = vec![0.0f32; cols];
        for p in 0..pairs {
            let lo = &w[2 * p * cols..(2 * p + 1) * cols];
            let hi =
                if 2 * p + 1 < rows { &w[(2 * p + 1) * cols..(2 * p + 2) * cols] } else { &zeros };
            for panel in 0..panels {
                let c0 = panel * LANES;
                let c1 = (c0 + LANES).min(cols);
                let out = &mut data[(panel * stride + p) * LANES..][..c1 - c0];
                for ((o, &l), &h) in out.iter_mut().zip(&lo[c0..c1]).zip(&hi[c0..c1]) {
                    *o = pair(l, h);
                }
            }
        }
        let data = data.into();
        Self { data, rows, cols, pairs, stride }
    }

    /// The first `rows` rows alone, sharing the packing (no copy). A last pair that holds a row
    /// past `rows` multiplies it by the activations' zero padding.
    ///
    /// # Panics
    /// If `rows` is more than this packing holds (a bug in the caller).
    pub fn prefix(&self, rows: usize) -> Self {
        assert!(rows <= self.rows, "a prefix of {rows} rows of {}", self.rows);
        Self {
            data: self.data.clone(),
            rows,
            cols: self.cols,
            pairs: rows.div_ceil(2),
            stride: self.stride,
        }
    }

    /// Rows (the inner dimension of a product).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    fn panels(&self) -> usize {
        self.cols.div_ceil(LANES)
    }

    /// The bf16-rounded weight `(r, c)` as float32 (for tests and references).
    pub fn get(&self, r: usize, c: usize) -> f32 {
        let v = self.data[((c / LANES) * self.stride + r / 2) * LANES + c % LANES];
        from_bf16(if r.is_multiple_of(2) { v as u16 } else { (v >> 16) as u16 })
    }
}

/// Activations rounded to bf16 pairs (and AMX's staging sums), reused from call to call.
#[derive(Default, Debug)]
pub struct Bf16Scratch {
    a: Vec<u32>,
    c: Vec<f32>,
}

/// Where the sums of a product start.
#[derive(Clone, Copy, Debug)]
enum Init<'a> {
    /// From zero (the tests' non-accumulating products; the evaluator always has a bias).
    #[cfg_attr(not(test), expect(dead_code, reason = "constructed by the tests only"))]
    Zero,
    /// From `dst`'s contents.
    Dst,
    /// From a bias row (`n` values), in every row.
    Bias(&'a [f32]),
}

/// `dst[m x n] (row stride dst_stride) = bias + bf16(lhs[m x k]) * rhs` with `bias` (`n` values)
/// in every row: the dense layer's product. On AMX the bias is loaded straight into the tiles of
/// sums (no broadcast copy through memory). Float32 sums, single-threaded, with this CPU's
/// [`kernel`].
///
/// # Panics
/// If an extent does not fit its slice, `lhs.cols != rhs.rows()` or `bias` is not `rhs.cols()`
/// long: a bug in the caller.
pub fn matmul_bias(
    dst: &mut [f32],
    dst_stride: usize,
    lhs: Mat<'_>,
    rhs: &PackedBf16,
    bias: &[f32],
    scratch: &mut Bf16Scratch,
) {
    assert_eq!(bias.len(), rhs.cols, "bias length");
    product(dst, dst_stride, lhs, rhs, Init::Bias(bias), scratch, kernel());
}

/// `dst = (accumulate ? dst : 0) + bf16(lhs) * rhs` with a given kernel (the tests compare
/// kernels through it).
#[cfg(test)]
fn matmul_with(
    dst: &mut [f32],
    dst_stride: usize,
    lhs: Mat<'_>,
    rhs: &PackedBf16,
    accumulate: bool,
    scratch: &mut Bf16Scratch,
    kernel: Kernel,
) {
    let init = if accumulate { Init::Dst } else { Init::Zero };
    product(dst, dst_stride, lhs, rhs, init, scratch, kernel);
}

fn product(
    dst: &mut [f32],
    dst_stride: usize,
    lhs: Mat<'_>,
    rhs: &PackedBf16,
    init: Init<'_>,
    scratch: &mut Bf16Scratch,
    kernel: Kernel,
) {
    let (m, k, n) = (lhs.rows, lhs.cols, rhs.cols);
    assert_eq!(rhs.rows, k, "inner dimensions differ");
    lhs.check("lhs");
    Mat { data: dst, rows: m, cols: n, stride: dst_stride }.check("dst");
    if m == 0 || n == 0 {
        return;
    }
    // The kernels other than AMX start from dst: put the bias there.
    let init = match init {
        Init::Bias(bias) if kernel != Kernel::Amx => {
            for r in 0..m {
                dst[r * dst_stride..r * dst_stride + n].copy_from_slice(bias);
            }
            Init::Dst
        }
        other => other,
    };
    let accumulate = !matches!(init, Init::Zero);
    // Activations as bf16 pairs, `stride` pairs a row, rows padded to a whole AMX tile; the
    // padding is zeros.
    let sp = rhs.stride;
    let m_pad = m.div_ceil(LANES) * LANES;
    scratch.a.resize(m_pad * sp, 0);
    scratch.a[m * sp..].fill(0);
    #[cfg(target_arch = "x86_64")]
    if kernel != Kernel::Portable {
        // SAFETY: the CPU has avx512f, avx512bw and avx512bf16 (`kernel` checked); `lhs` was
        // checked to hold m rows of k at its stride, and `a` holds m_pad rows of sp pairs.
        unsafe { x86::convert(lhs, sp, &mut scratch.a) };
        match kernel {
            // SAFETY: as above, and the tile state was granted (`amx_usable`); `dst` holds m rows
            // of n at dst_stride (checked).
            Kernel::Amx => unsafe {
                x86::amx_matmul(dst, dst_stride, &scratch.a, m, rhs, init, &mut scratch.c)
            },
            // SAFETY: as above.
            _ => unsafe { x86::matmul(dst, dst_stride, &scratch.a, m, rhs, accumulate) },
        }
        return;
    }
    for r in 0..m {
        let row = &lhs.data[r * lhs.stride..r * lhs.stride + k];
        let out = &mut scratch.a[r * sp..(r + 1) * sp];
        for (p, o) in out.iter_mut().enumerate() {
            let at = |i: usize| row.get(i).copied().unwrap_or(0.0);
            *o = pair(at(2 * p), at(2 * p + 1));
        }
    }
    portable(dst, dst_stride, &scratch.a, m, rhs, accumulate);
}

/// The same sums as the kernel, one scalar at a time.
fn portable(dst: &mut [f32], dst_stride: usize, a: &[u32], m: usize, rhs: &PackedBf16, acc: bool) {
    let sp = rhs.stride;
    for r in 0..m {
        for c in 0..rhs.cols {
            let mut sum = if acc { dst[r * dst_stride + c] } else { 0.0 };
            for p in 0..rhs.pairs {
                let av = a[r * sp + p];
                let bv = rhs.data[((c / LANES) * sp + p) * LANES + c % LANES];
                sum += from_bf16(av as u16) * from_bf16(bv as u16)
                    + from_bf16((av >> 16) as u16) * from_bf16((bv >> 16) as u16);
            }
            dst[r * dst_stride + c] = sum;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! The x86 kernels: activation rounding, the `vdpbf16ps` kernel (tiles of up to 6 rows x 4
    //! panels, 24 accumulators in registers) and the AMX one.
    use std::arch::asm;
    use std::arch::x86_64::*;

    use super::super::gemm::Mat;
    use super::{Init, LANES, PackedBf16, TILE_PAIRS};

    /// Rounds `lhs` (m x k) into `a`: rows of `sp` bf16 pairs, zeros past `k`.
    ///
    /// # Safety
    /// avx512f, avx512bw and avx512bf16 present; `lhs` holds its rows (checked by the caller);
    /// `a` holds at least `lhs.rows * sp` pairs; `sp` is a multiple of 16.
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn convert(lhs: Mat<'_>, sp: usize, a: &mut [u32]) {
        let k = lhs.cols;
        let mask = |from: usize| -> u16 {
            let left = k.saturating_sub(from);
            if left >= 16 { 0xffff } else { (1u16 << left) - 1 }
        };
        assert!(a.len() >= lhs.rows * sp && sp.is_multiple_of(16), "pair buffer too short");
        for r in 0..lhs.rows {
            let row = unsafe { lhs.data.as_ptr().add(r * lhs.stride) };
            for chunk in 0..sp / 16 {
                let f = 32 * chunk;
                // Masked loads never touch memory past the row's k values.
                let lo = unsafe { _mm512_maskz_loadu_ps(mask(f), row.wrapping_add(f)) };
                let hi = unsafe { _mm512_maskz_loadu_ps(mask(f + 16), row.wrapping_add(f + 16)) };
                let pairs = _mm512_cvtne2ps_pbh(hi, lo);
                let out = unsafe { a.as_mut_ptr().add(r * sp + 16 * chunk) };
                unsafe {
                    _mm512_storeu_si512(
                        out as *mut __m512i,
                        std::mem::transmute::<__m512bh, __m512i>(pairs),
                    )
                };
            }
        }
    }

    /// The tile configuration: palette 1, all eight tiles 16 rows of 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        colsb: [u16; 16],
        rows: [u8; 16],
        reserved2: [u8; 16],
    }

    static CONFIG: TileConfig = TileConfig {
        palette: 1,
        start_row: 0,
        reserved: [0; 14],
        colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
        rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
        reserved2: [0; 16],
    };

    /// Whether the CPU has AMX-BF16 and the OS grants this process the tile state.
    pub(super) fn amx_usable() -> bool {
        // CPUID leaf 7: EDX bit 22 AMX-BF16, bit 24 AMX-TILE.
        let leaf = __cpuid_count(7, 0);
        if leaf.edx & (1 << 22) == 0 || leaf.edx & (1 << 24) == 0 {
            return false;
        }
        request_tile_state()
    }

    #[cfg(target_os = "linux")]
    fn request_tile_state() -> bool {
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: arch_prctl with ARCH_REQ_XCOMP_PERM takes two integers and touches no memory
        // of ours; it fails (non-zero) where the kernel does not support AMX.
        unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
    }

    #[cfg(not(target_os = "linux"))]
    fn request_tile_state() -> bool {
        false
    }

    /// `dst = init + a * rhs` on AMX tiles, 2 x 2 tiles (32 rows x 32 columns of sums) at a time.
    ///
    /// # Safety
    /// AMX usable ([`amx_usable`] returned true in this process); `a` holds `ceil(m / 16) * 16`
    /// rows of `rhs.stride` pairs; `dst` holds `m` rows of `rhs.cols` at `dst_stride`.
    pub(super) unsafe fn amx_matmul(
        dst: &mut [f32],
        dst_stride: usize,
        a: &[u32],
        m: usize,
        rhs: &PackedBf16,
        init: Init<'_>,
        stage: &mut Vec<f32>,
    ) {
        let n = rhs.cols;
        let sp = rhs.stride;
        let panels = rhs.panels();
        let row_tiles = m.div_ceil(LANES);
        assert!(a.len() >= row_tiles * LANES * sp, "pair buffer too short");
        assert!(rhs.data.len() >= panels * sp * LANES, "packed weights too short");
        // Sums straight in `dst` when it is made of whole tiles; else staged in a padded copy.
        let direct = m.is_multiple_of(LANES) && n.is_multiple_of(LANES);
        let tile_c_of = |c: *mut f32, c_stride: usize, i: usize, j: usize| {
            c.wrapping_add(i * LANES * c_stride + j * LANES)
        };
        let (c, c_stride): (*mut f32, usize) = if direct {
            if matches!(init, Init::Zero) {
                for r in 0..m {
                    dst[r * dst_stride..r * dst_stride + n].fill(0.0);
                }
            }
            (dst.as_mut_ptr(), dst_stride)
        } else {
            let w = panels * LANES;
            stage.clear();
            stage.resize(row_tiles * LANES * w, 0.0);
            for r in 0..m {
                let row = &mut stage[r * w..r * w + n];
                match init {
                    Init::Zero => {}
                    Init::Dst => row.copy_from_slice(&dst[r * dst_stride..r * dst_stride + n]),
                    Init::Bias(bias) => row.copy_from_slice(bias),
                }
            }
            (stage.as_mut_ptr(), w)
        };
        let tile_c = |i: usize, j: usize| tile_c_of(c, c_stride, i, j);
        // Tiles of sums start from C, or (a bias, direct) from the bias row at stride 0: the
        // same 64 bytes in all 16 rows.
        let (start, start_stride): (*const f32, usize) = match init {
            Init::Bias(bias) if direct => (bias.as_ptr(), 0),
            _ => (c, c_stride * 4),
        };
        let tile_start = |i: usize, j: usize| {
            if start_stride == 0 {
                start.wrapping_add(j * LANES)
            } else {
                tile_c(i, j) as *const f32
            }
        };
        let cs = c_stride * 4; // bytes
        let a_s = sp * 4;
        let b_s = LANES * 4;
        let chunks = sp / TILE_PAIRS;
        let tile_a = |i: usize, q: usize| a.as_ptr().wrapping_add(i * LANES * sp + q * TILE_PAIRS);
        let tile_b =
            |j: usize, q: usize| rhs.data.as_ptr().wrapping_add((j * sp + q * TILE_PAIRS) * LANES);
        // SAFETY (every block below): each tile load or store touches 16 rows of 64 bytes from
        // its pointer at its stride: C tiles lie inside `dst` (direct: m and n are whole tiles)
        // or `stage` (sized to whole tiles), a bias tile is one 64-byte piece of the bias row
        // (n values, n a multiple of 16) read 16 times at stride 0; A tiles inside `a` (whole row tiles of sp pairs);
        // B tiles inside `rhs.data` (sp pairs per panel). The tmm registers are not used by
        // compiled code, so their contents carry from one asm block to the next.
        unsafe { asm!("ldtilecfg [{}]", in(reg) &CONFIG as *const TileConfig, options(nostack)) };
        let mut i = 0;
        while i < row_tiles {
            let two_rows = i + 1 < row_tiles;
            let mut j = 0;
            while j < panels {
                if two_rows && j + 1 < panels {
                    unsafe {
                        asm!(
                            "tileloadd tmm0, [{c0} + {cs}*1]",
                            "tileloadd tmm1, [{c1} + {cs}*1]",
                            "tileloadd tmm2, [{c2} + {cs}*1]",
                            "tileloadd tmm3, [{c3} + {cs}*1]",
                            c0 = in(reg) tile_start(i, j), c1 = in(reg) tile_start(i, j + 1),
                            c2 = in(reg) tile_start(i + 1, j), c3 = in(reg) tile_start(i + 1, j + 1),
                            cs = in(reg) start_stride, options(nostack),
                        );
                    }
                    for q in 0..chunks {
                        unsafe {
                            asm!(
                                "tileloadd tmm4, [{a0} + {as_}*1]",
                                "tileloadd tmm5, [{a1} + {as_}*1]",
                                "tileloadd tmm6, [{b0} + {bs}*1]",
                                "tileloadd tmm7, [{b1} + {bs}*1]",
                                "tdpbf16ps tmm0, tmm4, tmm6",
                                "tdpbf16ps tmm1, tmm4, tmm7",
                                "tdpbf16ps tmm2, tmm5, tmm6",
                                "tdpbf16ps tmm3, tmm5, tmm7",
                                a0 = in(reg) tile_a(i, q), a1 = in(reg) tile_a(i + 1, q),
                                b0 = in(reg) tile_b(j, q), b1 = in(reg) tile_b(j + 1, q),
                                as_ = in(reg) a_s, bs = in(reg) b_s, options(nostack),
                            );
                        }
                    }
                    unsafe {
                        asm!(
                            "tilestored [{c0} + {cs}*1], tmm0",
                            "tilestored [{c1} + {cs}*1], tmm1",
                            "tilestored [{c2} + {cs}*1], tmm2",
                            "tilestored [{c3} + {cs}*1], tmm3",
                            c0 = in(reg) tile_c(i, j), c1 = in(reg) tile_c(i, j + 1),
                            c2 = in(reg) tile_c(i + 1, j), c3 = in(reg) tile_c(i + 1, j + 1),
                            cs = in(reg) cs, options(nostack),
                        );
                    }
                    j += 2;
                } else {
                    // The odd panel, or the last row tile: one tile (or two rows of one) at a time.
                    let rows = if two_rows && j + 1 >= panels { 2 } else { 1 };
                    for ii in i..i + rows {
                        unsafe {
                            asm!("tileloadd tmm0, [{c} + {cs}*1]", c = in(reg) tile_start(ii, j),
                                cs = in(reg) start_stride, options(nostack));
                        }
                        for q in 0..chunks {
                            unsafe {
                                asm!(
                                    "tileloadd tmm4, [{a0} + {as_}*1]",
                                    "tileloadd tmm6, [{b0} + {bs}*1]",
                                    "tdpbf16ps tmm0, tmm4, tmm6",
                                    a0 = in(reg) tile_a(ii, q), b0 = in(reg) tile_b(j, q),
                                    as_ = in(reg) a_s, bs = in(reg) b_s, options(nostack),
                                );
                            }
                        }
                        unsafe {
                            asm!("tilestored [{c} + {cs}*1], tmm0", c = in(reg) tile_c(ii, j),
                                cs = in(reg) cs, options(nostack));
                        }
                    }
                    j += 1;
                }
            }
            i += if two_rows { 2 } else { 1 };
        }
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
        if !direct {
            let w = c_stride;
            for r in 0..m {
                dst[r * dst_stride..r * dst_stride + n].copy_from_slice(&stage[r * w..r * w + n]);
            }
        }
    }

    /// Rows per tile.
    const MR: usize = 6;
    /// Panels per tile.
    const NV: usize = 4;

    /// # Safety
    /// avx512f and avx512bf16 present; `a` holds `m x rhs.pairs` pairs; `dst` holds `m` rows of
    /// `rhs.cols` at `dst_stride`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn matmul(
        dst: &mut [f32],
        dst_stride: usize,
        a: &[u32],
        m: usize,
        rhs: &PackedBf16,
        accumulate: bool,
    ) {
        let (pairs, sp) = (rhs.pairs, rhs.stride);
        let panels = rhs.panels();
        let tail = rhs.cols - (panels - 1) * LANES;
        let last_mask: u16 = if tail == LANES { 0xffff } else { (1u16 << tail) - 1 };
        let mut r0 = 0;
        while r0 < m {
            let mr = (m - r0).min(MR);
            let mut p0 = 0;
            while p0 < panels {
                let nv = (panels - p0).min(NV);
                let mask = if p0 + nv == panels { last_mask } else { 0xffff };
                let t = Tile {
                    dst: unsafe { dst.as_mut_ptr().add(r0 * dst_stride + p0 * LANES) },
                    dst_stride,
                    a: unsafe { a.as_ptr().add(r0 * sp) },
                    pairs,
                    stride: sp,
                    b: unsafe { rhs.data.as_ptr().add(p0 * sp * LANES) },
                    mask,
                    accumulate,
                };
                unsafe { dispatch(mr, nv, t) };
                p0 += nv;
            }
            r0 += mr;
        }
    }

    #[derive(Clone, Copy)]
    struct Tile {
        dst: *mut f32,
        dst_stride: usize,
        a: *const u32,
        /// Pairs to sum over.
        pairs: usize,
        /// Pairs between rows of `a` and between panels of `b`.
        stride: usize,
        b: *const u32,
        /// Columns of the tile's last panel that exist.
        mask: u16,
        accumulate: bool,
    }

    macro_rules! dispatch_table {
        ($mr:expr, $nv:expr, $t:expr; $($r:literal),*; $($v:literal),*) => {
            dispatch_table!(@rows $mr, $nv, $t; [$($r),*]; [$($v),*])
        };
        (@rows $mr:expr, $nv:expr, $t:expr; [$($r:literal),*]; $vs:tt) => {
            match $mr {
                $($r => dispatch_table!(@cols $r, $nv, $t; $vs),)*
                _ => unreachable!("tile rows"),
            }
        };
        (@cols $r:literal, $nv:expr, $t:expr; [$($v:literal),*]) => {
            match $nv {
                $($v => unsafe { tile::<$r, $v>($t) },)*
                _ => unreachable!("tile panels"),
            }
        };
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn dispatch(mr: usize, nv: usize, t: Tile) {
        dispatch_table!(mr, nv, t; 1, 2, 3, 4, 5, 6; 1, 2, 3, 4)
    }

    /// One `R x V` tile: `R` rows of `a`, `V` panels of `b`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    #[inline]
    unsafe fn tile<const R: usize, const V: usize>(t: Tile) {
        let panel_stride = t.stride * LANES;
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        if t.accumulate {
            for (r, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    let mask = if v + 1 == V { t.mask } else { 0xffff };
                    *x = unsafe {
                        _mm512_maskz_loadu_ps(mask, t.dst.add(r * t.dst_stride + v * LANES))
                    };
                }
            }
        }
        for p in 0..t.pairs {
            let mut b = [_mm512_setzero_si512(); V];
            for (v, bv) in b.iter_mut().enumerate() {
                *bv = unsafe {
                    _mm512_loadu_si512(t.b.add(v * panel_stride + p * LANES) as *const __m512i)
                };
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_epi32(unsafe { *t.a.add(r * t.stride + p) } as i32);
                let av: __m512bh = unsafe { std::mem::transmute(av) };
                for (x, &bv) in row.iter_mut().zip(&b) {
                    let bv: __m512bh = unsafe { std::mem::transmute(bv) };
                    *x = _mm512_dpbf16_ps(*x, av, bv);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for (v, &x) in row.iter().enumerate() {
                let mask = if v + 1 == V { t.mask } else { 0xffff };
                unsafe { _mm512_mask_storeu_ps(t.dst.add(r * t.dst_stride + v * LANES), mask, x) };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        assert_eq!(from_bf16(to_bf16(1.0)), 1.0);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even one (1).
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0);
        // Just above halfway rounds up.
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0 + 1.0 / 65536.0)), 1.0 + 1.0 / 128.0);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        let mut worst = 0.0f32;
        for i in 1..10_000 {
            let x = (i as f32 * 0.731).sin() * 10f32.powi(i % 7 - 3);
            worst = worst.max(((from_bf16(to_bf16(x)) - x) / x).abs());
        }
        assert!(worst <= 1.0 / 256.0, "relative rounding error {worst}");
    }

    /// Both paths against a float64 product of the bf16-rounded operands, over shapes with
    /// partial tiles (rows not a multiple of 6, columns not of 16, odd inner dimension).
    #[test]
    fn kernel_and_portable_match_the_rounded_product() {
        let paths: &[Kernel] = match kernel() {
            Kernel::Amx => &[Kernel::Portable, Kernel::Avx512, Kernel::Amx],
            Kernel::Avx512 => &[Kernel::Portable, Kernel::Avx512],
            Kernel::Portable => &[Kernel::Portable],
        };
        eprintln!("kernels tested: {paths:?}");
        for &(m, k, n) in &[
            (1, 1, 1),
            (7, 5, 17),
            (13, 80, 256),
            (128, 64, 32),
            (6, 16, 64),
            (3, 3, 70),
            (48, 80, 48),
            (32, 33, 32),
        ] {
            let lhs: Vec<f32> = (0..m * (k + 2)).map(|i| (i as f32 * 0.37).sin()).collect();
            let w: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.113).cos() * 0.5).collect();
            let packed = PackedBf16::pack(&w, k, n);
            let view = Mat { data: &lhs, rows: m, cols: k, stride: k + 2 };
            for &simd in paths {
                let stride = n + 3;
                let mut dst = vec![0.25f32; m * stride];
                let mut scratch = Bf16Scratch::default();
                matmul_with(&mut dst, stride, view, &packed, true, &mut scratch, simd);
                for r in 0..m {
                    for c in 0..n {
                        let mut want = 0.25f64;
                        for i in 0..k {
                            let a = from_bf16(to_bf16(lhs[r * (k + 2) + i])) as f64;
                            want += a * packed.get(i, c) as f64;
                        }
                        let got = dst[r * stride + c] as f64;
                        assert!(
                            (got - want).abs() < 1e-5 * (1.0 + want.abs()) * (k as f64).sqrt(),
                            "{simd:?} ({m},{k},{n}) at ({r},{c}): {got} vs {want}"
                        );
                    }
                    for c in n..stride {
                        assert_eq!(dst[r * stride + c], 0.25, "padding column {c} untouched");
                    }
                }
                // Without accumulation the old contents do not count.
                let mut fresh = vec![9.0f32; m * stride];
                matmul_with(&mut fresh, stride, view, &packed, false, &mut scratch, simd);
                let d = (fresh[0] - (dst[0] - 0.25)).abs();
                assert!(d < 1e-5, "{simd:?}: non-accumulating product off by {d}");
            }
        }
    }

    #[test]
    fn bias_products_match_broadcast_then_accumulate() {
        for &(m, k, n) in &[(32, 80, 256), (44, 22, 30), (128, 64, 32), (5, 7, 16)] {
            let lhs: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.29).sin()).collect();
            let w: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.07).cos()).collect();
            let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.01 - 0.1).collect();
            let packed = PackedBf16::pack(&w, k, n);
            let view = Mat::dense(&lhs, m, k);
            let mut scratch = Bf16Scratch::default();
            let mut with_bias = vec![5.0f32; m * n];
            matmul_bias(&mut with_bias, n, view, &packed, &bias, &mut scratch);
            let mut want = bias.repeat(m);
            matmul_with(&mut want, n, view, &packed, true, &mut scratch, Kernel::Portable);
            let d = with_bias.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(d < 1e-4, "({m},{k},{n}) with {:?}: differs by {d}", kernel());
        }
    }

    #[test]
    fn packing_keeps_every_weight() {
        let w: Vec<f32> = (0..5 * 19).map(|i| i as f32).collect();
        let p = PackedBf16::pack(&w, 5, 19);
        for r in 0..5 {
            for c in 0..19 {
                assert_eq!(p.get(r, c), w[r * 19 + c], "({r},{c})");
            }
        }
        assert_eq!((p.rows(), p.cols()), (5, 19));
    }

    #[test]
    fn a_prefix_computes_what_the_first_rows_packed_alone_do() {
        // Even and odd prefixes (an odd one's last pair holds a row past it).
        let (k, n, m) = (13, 37, 9);
        let w: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.13).cos()).collect();
        let full = PackedBf16::pack(&w, k, n);
        for rows in [1, 6, 7, 13] {
            let lhs: Vec<f32> = (0..m * rows).map(|i| (i as f32 * 0.41).sin()).collect();
            let view = Mat::dense(&lhs, m, rows);
            let alone = PackedBf16::pack(&w[..rows * n], rows, n);
            let bias = vec![0.5f32; n];
            let mut scratch = Bf16Scratch::default();
            let (mut a, mut b) = (vec![0.0f32; m * n], vec![0.0f32; m * n]);
            matmul_bias(&mut a, n, view, &full.prefix(rows), &bias, &mut scratch);
            matmul_bias(&mut b, n, view, &alone, &bias, &mut scratch);
            assert_eq!(a, b, "{rows} rows");
        }
    }
}
