//! The register tile: `acc[r][j] += Σ_k a[r][k] · b[k][j]` over a
//! `[kc][PANEL]` block of a packed weight panel, with up to
//! [`MAX_TILE_ROWS`] rows.
//!
//! Each ISA gets its own tile shape, chosen from how many accumulators its
//! vector registers hold, while every ISA reads the same `[kc][64]` panels:
//!
//! - **AVX-512** (32 zmm): 6 rows × 64 columns. 24 accumulators, the four
//!   zmm of the panel row and one broadcast: 29 registers. Every panel
//!   value loaded feeds 6 FMAs.
//! - **AVX2 + FMA** (16 ymm): 6 rows × 16 columns, looping over the panel's
//!   four 16-column quarters. 12 accumulators, 2 ymm for the quarter's panel
//!   row (one 64-byte line per k) and one broadcast: 15 registers. A 6 × 64
//!   tile needs 48 ymm accumulators: compiled for AVX2 it put a stack load
//!   and store around most FMAs, and a 1 × 64 tile feeds each panel load to
//!   one FMA only. 6 × 16 is the shape BLIS and MLAS use for Haswell-class
//!   cores; each panel load feeds 6 FMAs.
//! - **NEON** (aarch64, 32 × 128-bit): 6 rows × 16 columns too: 24
//!   accumulators, 4 registers of panel row, and the row's value as the
//!   scalar operand of `fmla` by element (checked in the aarch64 assembly;
//!   not run: no aarch64 machine measured it).
//! - **Portable** (SSE2 baseline, unfused): unchanged, 6 × 64; it is the
//!   scalar reference of the fast backend, not a speed path.
//!
//! Fewer rows take wider columns where accumulators and panel row still fit
//! (AVX2 and NEON: 2 rows × 32), and one row always takes the whole panel
//! (8 ymm, 16 q), so the batch-1 GEMV keeps reading each panel line once,
//! prefetching ahead.
//!
//! Whatever the shape, each `acc[r][j]` is the same chain of multiply-adds
//! over k in order, so the result of a row does not depend on the tile's
//! shape, its row count, or which other rows share it: the AVX2, AVX-512 and
//! NEON tiles give the same bits (all fused), and so do 1 and 6 rows.
//!
//! The bodies are portable Rust that LLVM autovectorizes inside each ISA's
//! `#[target_feature]` copy; the accumulators stay in registers (checked in
//! the release binary's disassembly: no stack traffic in the k loop).

use super::{prefetch_hint, MulAdd, PANEL, PREFETCH_BYTES};

/// Most rows (windows, or conv output positions) one tile call computes.
pub const MAX_TILE_ROWS: usize = 6;

/// f32 lanes of the vector registers a tile may hold, accumulators and
/// panel row together: all registers but one, which takes the broadcast.
/// AVX-512: 31 zmm of 16.
#[cfg_attr(not(any(target_arch = "x86_64", test)), allow(dead_code))]
pub(super) const AVX512_TILE_FLOATS: usize = 31 * 16;
/// AVX2: 15 ymm of 8.
#[cfg_attr(not(any(target_arch = "x86_64", test)), allow(dead_code))]
pub(super) const AVX2_TILE_FLOATS: usize = 15 * 8;
/// NEON: 31 q registers of 4.
#[cfg_attr(not(any(target_arch = "aarch64", test)), allow(dead_code))]
pub(super) const NEON_TILE_FLOATS: usize = 31 * 4;
/// Portable: the whole 6 × 64 tile, as it always was (its speed is not the
/// point: it is the unfused reference).
pub(super) const PORTABLE_TILE_FLOATS: usize = (MAX_TILE_ROWS + 1) * PANEL;

/// Columns per pass of a `rows`-row tile on an ISA whose registers hold
/// `tile_floats` lanes: the widest of 64, 32 and 16 whose `rows`
/// accumulators and one panel row fit, 16 at the least. One row always
/// takes the whole panel: each panel value then feeds one FMA, which reads
/// it as a memory operand, so only the accumulators need registers.
pub(super) const fn tile_columns(rows: usize, tile_floats: usize) -> usize {
    if rows <= 1 || (rows + 1) * PANEL <= tile_floats {
        PANEL
    } else if (rows + 1) * PANEL / 2 <= tile_floats {
        PANEL / 2
    } else {
        PANEL / 4
    }
}

/// The tile for `R` rows on an ISA whose registers hold `tile_floats` lanes:
/// [`tile_columns`] picks the column pass width at compile time.
#[inline(always)]
pub(super) fn tile_for<const R: usize, const STREAM: bool, M: MulAdd>(
    tile_floats: usize,
    a: [&[f32]; R],
    b: &[f32],
    acc: &mut [[f32; PANEL]; R],
) {
    match tile_columns(R, tile_floats) {
        PANEL => tile_generic::<R, PANEL, STREAM, M>(a, b, acc),
        32 => tile_generic::<R, 32, STREAM, M>(a, b, acc),
        _ => tile_generic::<R, 16, STREAM, M>(a, b, acc),
    }
}

/// `acc[r][j] += Σ_k a[r][k] · b[k][j]` for `k < kc = b.len() / PANEL`,
/// `W` columns at a time.
///
/// `b` is a `[kc][PANEL]` block of a packed panel; each `a[r]` holds at least
/// `kc` values. The sum runs in k order for every row and column, whatever
/// `R` and `W` are, so a window's result does not depend on how many
/// windows share the tile nor on the ISA's tile shape.
#[inline(always)]
fn tile_generic<const R: usize, const W: usize, const STREAM: bool, M: MulAdd>(
    a: [&[f32]; R],
    b: &[f32],
    acc: &mut [[f32; PANEL]; R],
) {
    let kc = b.len() / PANEL;
    for row in &a {
        assert!(row.len() >= kc, "tile row shorter than the panel block");
    }
    for pass in 0..PANEL / W {
        let c0 = pass * W;
        let mut t: [[f32; W]; R] =
            std::array::from_fn(|r| acc[r][c0..c0 + W].try_into().expect("W columns"));
        for (k, bk) in b.chunks_exact(PANEL).enumerate() {
            let bk: &[f32; W] = bk[c0..c0 + W].try_into().expect("W columns");
            if STREAM && R == 1 && W == PANEL {
                // One row streams the block from memory (the batch-1 GEMV):
                // keep lines ahead in flight. More rows reuse it from L1, and
                // a block widened into scratch is in L1 already.
                for line in 0..PANEL / 16 {
                    prefetch_hint(bk[line * 16..].as_ptr(), PREFETCH_BYTES);
                }
            }
            for r in 0..R {
                // SAFETY: k < kc ≤ a[r].len(), asserted above. The checked
                // index costs half the tile's speed: its branch sits between
                // the FMAs.
                let av = unsafe { *a[r].get_unchecked(k) };
                for j in 0..W {
                    t[r][j] = M::mul_add(av, bk[j], t[r][j]);
                }
            }
        }
        for r in 0..R {
            acc[r][c0..c0 + W].copy_from_slice(&t[r]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Isa, Kernels};
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0
            })
            .collect()
    }

    #[test]
    fn column_passes_fit_each_isa_budget() {
        assert_eq!(tile_columns(6, AVX512_TILE_FLOATS), 64);
        assert_eq!(tile_columns(6, AVX2_TILE_FLOATS), 16);
        assert_eq!(tile_columns(3, AVX2_TILE_FLOATS), 16);
        assert_eq!(tile_columns(2, AVX2_TILE_FLOATS), 32);
        assert_eq!(tile_columns(1, AVX2_TILE_FLOATS), 64);
        assert_eq!(tile_columns(6, NEON_TILE_FLOATS), 16);
        assert_eq!(tile_columns(6, PORTABLE_TILE_FLOATS), 64);
        for rows in 2..=MAX_TILE_ROWS {
            for floats in [AVX512_TILE_FLOATS, AVX2_TILE_FLOATS, NEON_TILE_FLOATS] {
                let w = tile_columns(rows, floats);
                assert!((rows + 1) * w <= floats, "{rows} rows × {w} over {floats}");
            }
        }
    }

    /// Each row of a 6-row tile has the bits of the same row alone, on every
    /// ISA here, and every fused ISA gives the bits of one `mul_add` chain
    /// per value in k order: the tile's shape changes nothing.
    #[test]
    fn every_row_count_and_fused_isa_gives_the_bits_of_one_chain() {
        let kc = 131;
        let a: Vec<Vec<f32>> = (0..MAX_TILE_ROWS)
            .map(|r| values(kc, 10 + r as u32))
            .collect();
        let b = values(kc * PANEL, 3);
        let start = values(MAX_TILE_ROWS * PANEL, 4);
        let chain: Vec<[f32; PANEL]> = (0..MAX_TILE_ROWS)
            .map(|r| {
                std::array::from_fn(|j| {
                    (0..kc).fold(start[r * PANEL + j], |s, k| {
                        a[r][k].mul_add(b[k * PANEL + j], s)
                    })
                })
            })
            .collect();
        let rows: Vec<&[f32]> = a.iter().map(|r| r.as_slice()).collect();
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Neon, Isa::Portable] {
            let Some(kernels) = Kernels::new(isa) else {
                continue;
            };
            let initial: Vec<[f32; PANEL]> = start
                .chunks_exact(PANEL)
                .map(|c| c.try_into().unwrap())
                .collect();
            let mut all = initial.clone();
            kernels.tile_rows(&rows, &b, &mut all);
            for n in 1..MAX_TILE_ROWS {
                let mut some = initial[..n].to_vec();
                kernels.tile_rows(&rows[..n], &b, &mut some);
                assert_eq!(some[..], all[..n], "{isa}: {n} rows against 6");
            }
            if isa != Isa::Portable {
                assert_eq!(all, chain, "{isa}: against one fused chain per value");
            }
        }
    }
}
