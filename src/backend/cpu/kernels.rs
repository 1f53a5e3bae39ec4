//! The native backend's inner loops, written once as portable Rust and
//! compiled several times: for AVX-512, for AVX2 + FMA (both behind
//! `#[target_feature]`, chosen at run time), and as the plain portable path
//! that any target runs. On aarch64, NEON is part of the baseline, so the
//! portable code with fused multiply-adds is the NEON path.
//!
//! The register tile has one shape per ISA, picked from its register count
//! when each ISA's copy is compiled: 6 × 64 on AVX-512 (24 of 32 zmm),
//! 6 × 16 over the panel's four 16-column quarters on AVX2 (12 of 16 ymm)
//! and NEON (24 of 32 q); `kernels/tile.rs` says why each has its shape.
//!
//! Why not intrinsics throughout: the register-blocked tile autovectorizes
//! to those accumulators under each ISA's features (AVX-512 measured ~150
//! GFLOP/s on one Sapphire Rapids core, 80 % of its FMA peak), and one
//! source for every ISA keeps the paths from drifting apart. Intrinsics are
//! used only for the f16 → f32 widening, which LLVM cannot infer, and the
//! ceilings' loops.
//!
//! # The register tile
//!
//! `acc[r][j] += Σ_k a[r][k] · b[k][j]` over a `[kc][64]` panel block, for
//! up to [`MAX_TILE_ROWS`] rows; each value is one chain of multiply-adds in
//! k order, so results do not depend on the row count or the ISA's shape.

use std::fmt;

/// Output columns per packed weight panel: four 16-lane AVX-512 vectors.
pub const PANEL: usize = 64;
use tile::tile_for;
pub use tile::MAX_TILE_ROWS;

/// The register tile, one shape per ISA (see its module docs).
mod tile;

/// The instruction set a kernel runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Isa {
    /// x86-64 with AVX-512F (16-lane FMA).
    Avx512,
    /// x86-64 with AVX2, FMA and F16C (8-lane FMA).
    Avx2,
    /// aarch64: the portable code with fused multiply-adds, which NEON runs.
    Neon,
    /// Plain Rust, unfused multiply and add, no target features: the
    /// scalar reference path of the fast backend (baseline SSE2 on x86-64).
    Portable,
}

impl Isa {
    /// The best instruction set this machine supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("f16c")
            {
                return Isa::Avx2;
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            return Isa::Neon;
        }
        #[allow(unreachable_code)]
        Isa::Portable
    }

    /// Whether this machine can run `self`.
    pub fn is_supported(self) -> bool {
        match (self, Isa::detect()) {
            (Isa::Portable, _) => true,
            (a, b) if a == b => true,
            (Isa::Avx2, Isa::Avx512) => true,
            _ => false,
        }
    }

    /// The name used by `--cpu-isa` and `RLCNN_CPU_ISA`.
    pub fn as_str(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Neon => "neon",
            Isa::Portable => "portable",
        }
    }

    /// The ISA named `avx512`, `avx2`, `neon` or `portable`.
    pub fn parse(s: &str) -> Option<Isa> {
        [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Portable]
            .into_iter()
            .find(|i| i.as_str() == s)
    }

    /// Rows per tile call: [`MAX_TILE_ROWS`] on every ISA, each with its
    /// own column width so that the accumulators stay in registers (6 × 16
    /// on AVX2 and NEON, 6 × 64 on AVX-512).
    pub fn tile_rows(self) -> usize {
        MAX_TILE_ROWS
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How a kernel multiplies and adds: fused where the ISA has FMA, else the
/// two rounded operations (`mul_add` without FMA hardware is a slow libm call).
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}
struct Fused;
struct Unfused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}
impl MulAdd for Unfused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// Geometry of the two convolution blocks of every CNN in the model: a
/// 400 × 6 window, 3 × 3 kernels with padding 1, 64 channels, 2 × 2 'same'
/// pools (400 × 6 → 200 × 3 → 100 × 2).
pub mod geometry {
    /// Window samples: the conv input's height.
    pub const IN_H: usize = crate::core::model::WINDOW_SAMPLES;
    /// Axes: the conv input's width.
    pub const IN_W: usize = crate::core::model::AXES;
    /// Channels of both convolutions.
    pub const CHANNELS: usize = 64;
    /// After the first pool.
    pub const POOL1_H: usize = IN_H / 2;
    /// Columns after the first pool.
    pub const POOL1_W: usize = IN_W / 2;
    /// After the second pool ('same': 3 columns → 2, the last one alone).
    pub const POOL2_H: usize = POOL1_H / 2;
    /// Columns after the second pool.
    pub const POOL2_W: usize = POOL1_W.div_ceil(2);
    /// Features into the first dense layer, ordered (h, w, c).
    pub const FEATURES: usize = POOL2_H * POOL2_W * CHANNELS;
    /// Columns of a slab row: the pooled map's 3 plus a zero column each side.
    pub const SLAB_W: usize = POOL1_W + 2;
    /// conv2's taps per output, ordered (ky, kx, c): 3 × 3 × 64.
    pub const CONV2_K: usize = 9 * CHANNELS;
    /// One ky row of conv2's taps: 3 neighbouring slab cells, contiguous.
    pub const CONV2_KY_SPAN: usize = 3 * CHANNELS;
}

use geometry::*;

/// conv1 (1 → 64 channels, batch norm folded in) with ReLU and the 2 × 2
/// pool fused: writes pooled rows `first .. first + count` of the 200 into
/// `slab` rows `slab_row0 ..`, columns 1..=3 (the zero border stays).
///
/// `weights` is `[9 taps][64]`, `bias` `[64]`. Pooling before the bias and
/// ReLU is exact: both are the same per channel and monotonic.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn conv1_pool_generic<M: MulAdd>(
    window: &[f32],
    weights: &[f32],
    bias: &[f32],
    first: usize,
    count: usize,
    slab: &mut [f32],
    slab_row0: usize,
) {
    let weights = &weights[..9 * CHANNELS];
    let bias: &[f32; CHANNELS] = bias[..CHANNELS].try_into().expect("64 biases");
    for i in 0..count {
        let hp = first + i;
        for wp in 0..POOL1_W {
            let mut best = [f32::NEG_INFINITY; CHANNELS];
            for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let (h, w) = (2 * hp + dy, 2 * wp + dx);
                let mut acc = [0.0f32; CHANNELS];
                for ky in 0..3 {
                    // Input row h + ky − 1, skipped in the zero padding.
                    let Some(y) = (h + ky).checked_sub(1).filter(|y| *y < IN_H) else {
                        continue;
                    };
                    for kx in 0..3 {
                        let Some(x) = (w + kx).checked_sub(1).filter(|x| *x < IN_W) else {
                            continue;
                        };
                        let v = window[y * IN_W + x];
                        let tap: &[f32; CHANNELS] = weights[(ky * 3 + kx) * CHANNELS..][..CHANNELS]
                            .try_into()
                            .expect("64 weights per tap");
                        for c in 0..CHANNELS {
                            acc[c] = M::mul_add(v, tap[c], acc[c]);
                        }
                    }
                }
                for c in 0..CHANNELS {
                    best[c] = best[c].max(acc[c]);
                }
            }
            let at = ((slab_row0 + i) * SLAB_W + wp + 1) * CHANNELS;
            for (o, (b, v)) in slab[at..at + CHANNELS]
                .iter_mut()
                .zip(bias.iter().zip(best))
            {
                *o = (v + b).max(0.0);
            }
        }
    }
}

/// conv2 (64 → 64, batch norm folded in) with ReLU and the 'same' 2 × 2
/// pool fused, for `rows` pooled output rows: pooled row `i` reads slab rows
/// `2i .. 2i + 4` and writes `out[i * 128 ..][..128]` ((w, c) order).
///
/// The six conv outputs under one pooled row (2 rows × 3 columns) are one
/// tile: their patches are three 192-value runs of the slab (one per ky),
/// so the GEMM reads the slab in place (implicit im2col). `weights` is
/// `[576 taps (ky, kx, c)][64]`.
#[inline(always)]
fn conv2_pool_generic<M: MulAdd>(
    tile_floats: usize,
    slab: &[f32],
    weights: &[f32],
    bias: &[f32],
    rows: usize,
    out: &mut [f32],
) {
    let bias: &[f32; CHANNELS] = bias[..CHANNELS].try_into().expect("64 biases");
    for i in 0..rows {
        let mut acc = [[0.0f32; PANEL]; 6];
        for ky in 0..3 {
            let patches: [&[f32]; 6] = std::array::from_fn(|t| {
                let (dy, w) = (t / 3, t % 3);
                &slab[((2 * i + dy + ky) * SLAB_W + w) * CHANNELS..][..CONV2_KY_SPAN]
            });
            let block = &weights[ky * CONV2_KY_SPAN * PANEL..][..CONV2_KY_SPAN * PANEL];
            tile_for::<6, false, M>(tile_floats, patches, block, &mut acc);
        }
        // 'same' pooling of 3 columns: (0, 1) and (2, padding).
        let o = &mut out[i * POOL2_W * CHANNELS..][..POOL2_W * CHANNELS];
        for c in 0..CHANNELS {
            let left = acc[0][c].max(acc[1][c]).max(acc[3][c]).max(acc[4][c]);
            let right = acc[2][c].max(acc[5][c]);
            o[c] = (left + bias[c]).max(0.0);
            o[CHANNELS + c] = (right + bias[c]).max(0.0);
        }
    }
}

/// The FMA ceiling's loop on the portable path: 16 independent chains.
fn fma_loop_portable(iterations: usize) -> f32 {
    let a: f32 = std::hint::black_box(0.999);
    let b: f32 = std::hint::black_box(1e-3);
    let mut t = [std::hint::black_box(1.0f32); 16];
    for _ in 0..iterations {
        for v in t.iter_mut() {
            *v = *v * a + b;
        }
    }
    t.iter().sum()
}

/// The read ceiling's loop: sums `data` into 8 × 16 independent lanes.
#[inline(always)]
fn read_sum_generic(data: &[f32]) -> f32 {
    let mut acc = [[0.0f32; 16]; 8];
    let chunks = data.chunks_exact(128);
    let tail: f32 = chunks.remainder().iter().sum();
    for chunk in chunks {
        for (r, row) in acc.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += chunk[r * 16 + j];
            }
        }
    }
    acc.iter().flatten().sum::<f32>() + tail
}

/// int8 weights to f32 (unscaled: the row scale is applied to the sum).
#[inline(always)]
fn widen_i8_generic(src: &[i8], dst: &mut [f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = *s as f32;
    }
}

/// One set of entry points per ISA, all compiled from the generic bodies
/// above. The functions are `unsafe` only because the `#[target_feature]`
/// copies need the features present; [`Kernels`] checks that once.
macro_rules! entry_points {
    ($name:ident, $madd:ty, $tile_floats:expr $(, $features:literal)?) => {
        #[allow(clippy::too_many_arguments)]
        mod $name {
            use super::*;

            $(#[target_feature(enable = $features)])?
            pub unsafe fn tile<const R: usize, const STREAM: bool>(
                a: [&[f32]; R],
                b: &[f32],
                acc: &mut [[f32; PANEL]; R],
            ) {
                tile_for::<R, STREAM, $madd>($tile_floats, a, b, acc)
            }

            $(#[target_feature(enable = $features)])?
            pub unsafe fn conv1_pool(
                window: &[f32],
                weights: &[f32],
                bias: &[f32],
                first: usize,
                count: usize,
                slab: &mut [f32],
                slab_row0: usize,
            ) {
                conv1_pool_generic::<$madd>(window, weights, bias, first, count, slab, slab_row0)
            }

            $(#[target_feature(enable = $features)])?
            pub unsafe fn conv2_pool(
                slab: &[f32],
                weights: &[f32],
                bias: &[f32],
                rows: usize,
                out: &mut [f32],
            ) {
                conv2_pool_generic::<$madd>($tile_floats, slab, weights, bias, rows, out)
            }

            #[allow(dead_code)] // AVX-512 has its own
            $(#[target_feature(enable = $features)])?
            pub unsafe fn read_sum(data: &[f32]) -> f32 {
                read_sum_generic(data)
            }

            #[allow(dead_code)] // x86-64 has its own, with prefetches
            $(#[target_feature(enable = $features)])?
            pub unsafe fn widen_i8(src: &[i8], dst: &mut [f32]) {
                widen_i8_generic(src, dst)
            }
        }
    };
}

entry_points!(portable, Unfused, tile::PORTABLE_TILE_FLOATS);
#[cfg(target_arch = "aarch64")]
entry_points!(neon, Fused, tile::NEON_TILE_FLOATS);
#[cfg(target_arch = "x86_64")]
entry_points!(
    avx512,
    Fused,
    tile::AVX512_TILE_FLOATS,
    "avx512f,avx512vl,fma"
);
#[cfg(target_arch = "x86_64")]
entry_points!(avx2, Fused, tile::AVX2_TILE_FLOATS, "avx2,fma,f16c");

/// Bytes ahead of the read position that the widening loops prefetch. Their
/// loads are few per cache line next to the conversions and stores, so the
/// out-of-order window alone keeps too few lines in flight to stream from
/// memory at the rate the f32 GEMV does; a prefetch per line restores it.
const PREFETCH_BYTES: usize = 4096;

/// A prefetch of the line `bytes_ahead` past `p`: a hint only, it reads
/// nothing architecturally and never faults (`wrapping_add` keeps the
/// address arithmetic defined past the slice's end). SSE, so every x86-64
/// has it; a no-op elsewhere.
#[inline(always)]
pub(super) fn prefetch_hint<T>(p: *const T, bytes_ahead: usize) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: see above; `_mm_prefetch` has no memory effect.
    unsafe {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>((p as *const i8).wrapping_add(bytes_ahead))
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (p, bytes_ahead);
}

/// The ceilings' loops on x86-64: 12 independent FMA chains (FMA latency 4
/// cycles × 2 ports needs 8), and an AVX-512 read, written with intrinsics:
/// LLVM turned the portable forms of these two into gathers and scatters
/// under `avx512f` (measured 5–9 GFLOP/s).
#[cfg(target_arch = "x86_64")]
mod fma_x86;

/// f16 bits and int8 to f32 with the hardware conversions, one 64-byte
/// source line per iteration, prefetching ahead.
#[cfg(target_arch = "x86_64")]
mod widen_x86;

fn widen_f16_portable(src: &[u16], dst: &mut [f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d = half::f16::from_bits(*s).to_f32();
    }
}

/// Calls one entry point of [`entry_points!`] on the ISA `$isa`.
///
/// SAFETY (every arm): callers pass `self.isa` of a [`Kernels`], which
/// passed [`Isa::is_supported`] when it was made, so the target features
/// the called copy was compiled for are present.
macro_rules! on_isa {
    ($isa:expr, $f:ident $(::<$($g:ident),*>)? ($($arg:expr),*)) => {
        match $isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { avx512::$f $(::<$($g),*>)? ($($arg),*) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { avx2::$f $(::<$($g),*>)? ($($arg),*) },
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => unsafe { neon::$f $(::<$($g),*>)? ($($arg),*) },
            _ => unsafe { portable::$f $(::<$($g),*>)? ($($arg),*) },
        }
    };
}

/// The kernels for one ISA this machine supports: the only way to call
/// them, so that no `#[target_feature]` code runs without its features.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Kernels {
    isa: Isa,
}

impl Kernels {
    /// The kernels for `isa`, or `None` where this machine cannot run it.
    pub fn new(isa: Isa) -> Option<Kernels> {
        isa.is_supported().then_some(Kernels { isa })
    }

    /// The best this machine runs.
    pub fn best() -> Kernels {
        Kernels { isa: Isa::detect() }
    }

    /// The instruction set these kernels run.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// `acc[r][j] += Σ_k a[r][k] · b[k][j]` for the `[kc][PANEL]` block `b`
    /// (`kc = b.len() / PANEL`, each `a[r]` at least `kc` long): one tile of
    /// at most [`MAX_TILE_ROWS`] rows, in this ISA's register shape.
    pub fn tile<const R: usize>(&self, a: [&[f32]; R], b: &[f32], acc: &mut [[f32; PANEL]; R]) {
        self.tile_with::<R, false>(a, b, acc)
    }

    /// `STREAM`: `b` comes from memory, not cache; a one-row tile then
    /// prefetches ahead (the batch-1 GEMV).
    fn tile_with<const R: usize, const STREAM: bool>(
        &self,
        a: [&[f32]; R],
        b: &[f32],
        acc: &mut [[f32; PANEL]; R],
    ) {
        on_isa!(self.isa, tile::<R, STREAM>(a, b, acc))
    }

    /// Any number of rows up to [`MAX_TILE_ROWS`]: `a.len()` picks the tile.
    pub fn tile_rows(&self, a: &[&[f32]], b: &[f32], acc: &mut [[f32; PANEL]]) {
        self.tile_rows_with::<false>(a, b, acc)
    }

    /// [`Kernels::tile_rows`] for a block read straight from memory.
    pub fn tile_rows_streaming(&self, a: &[&[f32]], b: &[f32], acc: &mut [[f32; PANEL]]) {
        self.tile_rows_with::<true>(a, b, acc)
    }

    fn tile_rows_with<const STREAM: bool>(
        &self,
        a: &[&[f32]],
        b: &[f32],
        acc: &mut [[f32; PANEL]],
    ) {
        macro_rules! rows {
            ($r:literal) => {
                self.tile_with::<$r, STREAM>(
                    a.try_into().expect("row count"),
                    b,
                    acc.try_into().expect("row count"),
                )
            };
        }
        match a.len() {
            0 => {}
            1 => rows!(1),
            2 => rows!(2),
            3 => rows!(3),
            4 => rows!(4),
            5 => rows!(5),
            6 => rows!(6),
            n => panic!("tile of {n} rows: at most {MAX_TILE_ROWS}"),
        }
    }

    /// conv1 with ReLU and the 2 × 2 pool fused (see `conv1_pool_generic`).
    #[allow(clippy::too_many_arguments)]
    pub fn conv1_pool(
        &self,
        window: &[f32],
        weights: &[f32],
        bias: &[f32],
        first: usize,
        count: usize,
        slab: &mut [f32],
        slab_row0: usize,
    ) {
        on_isa!(
            self.isa,
            conv1_pool(window, weights, bias, first, count, slab, slab_row0)
        )
    }

    /// conv2 with ReLU and the 2 × 2 pool fused, as an implicit GEMM over
    /// the slab (see `conv2_pool_generic`).
    pub fn conv2_pool(
        &self,
        slab: &[f32],
        weights: &[f32],
        bias: &[f32],
        rows: usize,
        out: &mut [f32],
    ) {
        on_isa!(self.isa, conv2_pool(slab, weights, bias, rows, out))
    }

    /// Floating-point operations one iteration of [`Kernels::fma_loop`] makes.
    pub fn fma_loop_flops_per_iteration(&self) -> usize {
        match self.isa {
            Isa::Avx512 => 12 * 16 * 2,
            Isa::Avx2 => 12 * 8 * 2,
            _ => 16 * 2,
        }
    }

    /// The FMA ceiling's loop (independent multiply-add chains).
    pub fn fma_loop(&self, iterations: usize) -> f32 {
        // SAFETY: as in `tile`.
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { fma_x86::avx512(iterations) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { fma_x86::avx2(iterations) },
            _ => fma_loop_portable(iterations),
        }
    }

    /// The read ceiling's loop: the sum of `data`.
    pub fn read_sum(&self, data: &[f32]) -> f32 {
        // SAFETY: as in `tile`.
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { fma_x86::read_sum_avx512(data) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { avx2::read_sum(data) },
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => unsafe { neon::read_sum(data) },
            _ => unsafe { portable::read_sum(data) },
        }
    }

    /// f16 bits to f32, `min(src.len(), dst.len())` values.
    pub fn widen_f16(&self, src: &[u16], dst: &mut [f32]) {
        // SAFETY: as in `tile`; F16C comes with the AVX2 path's features.
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { widen_x86::f16_avx512(src, dst) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { widen_x86::f16_avx2(src, dst) },
            _ => widen_f16_portable(src, dst),
        }
    }

    /// int8 to f32, unscaled.
    pub fn widen_i8(&self, src: &[i8], dst: &mut [f32]) {
        // SAFETY: as in `tile`.
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { widen_x86::i8_avx512(src, dst) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { widen_x86::i8_avx2(src, dst) },
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => unsafe { neon::widen_i8(src, dst) },
            _ => unsafe { portable::widen_i8(src, dst) },
        }
    }
}
