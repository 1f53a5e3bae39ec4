//! f16 bits and int8 to f32 with the hardware conversions, one 64-byte
//! source line per iteration, prefetching ahead.

use super::{prefetch_hint as prefetch, PREFETCH_BYTES};
use std::arch::x86_64::*;

#[target_feature(enable = "avx512f")]
pub unsafe fn f16_avx512(src: &[u16], dst: &mut [f32]) {
    let n = src.len().min(dst.len());
    let whole = n / 32;
    for i in 0..whole {
        let (s, d) = (src[i * 32..].as_ptr(), dst[i * 32..].as_mut_ptr());
        prefetch(s, PREFETCH_BYTES);
        // SAFETY: i · 32 + 32 ≤ n, within both slices; unaligned
        // loads and stores.
        unsafe {
            let lo = _mm256_loadu_si256(s as *const __m256i);
            let hi = _mm256_loadu_si256(s.add(16) as *const __m256i);
            _mm512_storeu_ps(d, _mm512_cvtph_ps(lo));
            _mm512_storeu_ps(d.add(16), _mm512_cvtph_ps(hi));
        }
    }
    super::widen_f16_portable(&src[whole * 32..n], &mut dst[whole * 32..n]);
}

#[target_feature(enable = "avx2,f16c")]
pub unsafe fn f16_avx2(src: &[u16], dst: &mut [f32]) {
    let n = src.len().min(dst.len());
    let whole = n / 32;
    for i in 0..whole {
        let (s, d) = (src[i * 32..].as_ptr(), dst[i * 32..].as_mut_ptr());
        prefetch(s, PREFETCH_BYTES);
        for q in 0..4 {
            // SAFETY: as above, four runs of 8.
            unsafe {
                let v = _mm_loadu_si128(s.add(q * 8) as *const __m128i);
                _mm256_storeu_ps(d.add(q * 8), _mm256_cvtph_ps(v));
            }
        }
    }
    super::widen_f16_portable(&src[whole * 32..n], &mut dst[whole * 32..n]);
}

#[target_feature(enable = "avx512f")]
pub unsafe fn i8_avx512(src: &[i8], dst: &mut [f32]) {
    let n = src.len().min(dst.len());
    let whole = n / 64;
    for i in 0..whole {
        let (s, d) = (src[i * 64..].as_ptr(), dst[i * 64..].as_mut_ptr());
        prefetch(s, PREFETCH_BYTES);
        for q in 0..4 {
            // SAFETY: i · 64 + 64 ≤ n, within both slices.
            unsafe {
                let v = _mm_loadu_si128(s.add(q * 16) as *const __m128i);
                _mm512_storeu_ps(d.add(q * 16), _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(v)));
            }
        }
    }
    super::widen_i8_generic(&src[whole * 64..n], &mut dst[whole * 64..n]);
}

#[target_feature(enable = "avx2")]
pub unsafe fn i8_avx2(src: &[i8], dst: &mut [f32]) {
    let n = src.len().min(dst.len());
    let whole = n / 64;
    for i in 0..whole {
        let (s, d) = (src[i * 64..].as_ptr(), dst[i * 64..].as_mut_ptr());
        prefetch(s, PREFETCH_BYTES);
        for q in 0..8 {
            // SAFETY: as above, eight runs of 8.
            unsafe {
                let v = _mm_loadl_epi64(s.add(q * 8) as *const __m128i);
                _mm256_storeu_ps(d.add(q * 8), _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(v)));
            }
        }
    }
    super::widen_i8_generic(&src[whole * 64..n], &mut dst[whole * 64..n]);
}
