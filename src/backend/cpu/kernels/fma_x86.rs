//! The ceilings' loops on x86-64: 12 independent FMA chains (FMA latency 4
//! cycles × 2 ports needs 8), and an AVX-512 read, written with intrinsics:
//! LLVM turned the portable forms of these two into gathers and scatters
//! under `avx512f` (measured 5–9 GFLOP/s).

use std::arch::x86_64::*;

#[target_feature(enable = "avx512f")]
pub unsafe fn avx512(iterations: usize) -> f32 {
    let a = _mm512_set1_ps(std::hint::black_box(0.999));
    let b = _mm512_set1_ps(std::hint::black_box(1e-3));
    let mut t = [_mm512_set1_ps(std::hint::black_box(1.0)); 12];
    for _ in 0..iterations {
        for v in t.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let mut sum = _mm512_setzero_ps();
    for v in t {
        sum = _mm512_add_ps(sum, v);
    }
    _mm512_reduce_add_ps(sum)
}

#[target_feature(enable = "avx2,fma")]
pub unsafe fn avx2(iterations: usize) -> f32 {
    let a = _mm256_set1_ps(std::hint::black_box(0.999));
    let b = _mm256_set1_ps(std::hint::black_box(1e-3));
    let mut t = [_mm256_set1_ps(std::hint::black_box(1.0)); 12];
    for _ in 0..iterations {
        for v in t.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut lanes = [0.0f32; 8];
    let mut sum = _mm256_setzero_ps();
    for v in t {
        sum = _mm256_add_ps(sum, v);
    }
    // SAFETY: 8 floats into an 8-float array.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sum) };
    lanes.iter().sum()
}

/// The read ceiling on AVX-512: 8 independent sums of whole lines.
#[target_feature(enable = "avx512f")]
pub unsafe fn read_sum_avx512(data: &[f32]) -> f32 {
    let mut t = [_mm512_setzero_ps(); 8];
    let blocks = data.chunks_exact(128);
    let tail: f32 = blocks.remainder().iter().sum();
    for block in blocks {
        for (i, v) in t.iter_mut().enumerate() {
            // SAFETY: 16 floats at i · 16 of a 128-float block.
            *v = _mm512_add_ps(*v, unsafe { _mm512_loadu_ps(block.as_ptr().add(i * 16)) });
        }
    }
    let mut sum = _mm512_setzero_ps();
    for v in t {
        sum = _mm512_add_ps(sum, v);
    }
    _mm512_reduce_add_ps(sum) + tail
}
