//! The measured choice of kernel variant: every variant the device can run
//! is built on the real model and timed on the real shapes, the fastest is
//! kept, and the choice is cached per adapter, driver, model, precision and
//! kernel sources in the user's cache folder, so later engines start at
//! once. `--kernels` (or [`GpuBackend::with_kernel_variant`]) skips it.
//!
//! What "fastest" means follows what the engine is built for: an engine of
//! at most [`WIDE_SMALL_MAX_BATCH`] windows serves latency, so the variant
//! with the lowest batch-1 time wins; any larger engine serves throughput,
//! so the lowest time per window at [`pick_batch`] windows wins.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::backend::Backend;
use crate::core::rng::SplitMix64;
use crate::core::weights::ModelWeights;
use crate::core::window::{Window, WINDOW_VALUES};
use crate::error::Result;

use super::context::GpuContext;
use super::engine::GpuBackend;
use super::params::{KernelVariant, Precision, WIDE_SMALL_MAX_BATCH};
use super::shaders::ShaderFile;

/// Batch-1 runs timed per variant (the median is kept).
const BATCH_1_RUNS: usize = 3;

/// The batch the throughput pick times: the engine's, up to 32 (enough to
/// run each variant's large-batch kernels, short on a software adapter).
pub fn pick_batch(max_batch: u32) -> u32 {
    max_batch.clamp(1, 32)
}

/// One variant's measured times.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VariantTiming {
    /// The variant ([`KernelVariant::as_str`]).
    pub variant: String,
    /// Batch-1 end-to-end time, the median of three runs, milliseconds.
    pub batch_1_ms: f64,
    /// One batch of `batch` windows end to end, milliseconds.
    pub batch_ms: f64,
    /// Windows in that batch.
    pub batch: u32,
}

/// What the pick chose, and why.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct VariantPick {
    /// The variant chosen ([`KernelVariant::as_str`]).
    pub chosen: String,
    /// `latency` (batch-1 time) or `throughput` (time per window).
    pub criterion: String,
    /// Every candidate's times, in the order they were measured.
    pub timings: Vec<VariantTiming>,
    /// What the cache entry is for: adapter, driver, model, precision.
    pub key: String,
    /// Whether this pick was read from the cache rather than measured now.
    #[serde(skip)]
    pub from_cache: bool,
    /// The cache file, where there is a cache folder.
    #[serde(skip)]
    pub cache_file: Option<PathBuf>,
}

impl VariantPick {
    /// The chosen variant.
    pub fn variant(&self) -> Option<KernelVariant> {
        KernelVariant::from_name(&self.chosen)
    }
}

/// The user's cache folder for rlcnn: `$RLCNN_CACHE_DIR`, else
/// `$XDG_CACHE_HOME/rlcnn`, else `~/.cache/rlcnn`; `None` when none of them
/// can be named.
pub fn cache_dir() -> Option<PathBuf> {
    let var = |name: &str| std::env::var_os(name).filter(|v| !v.is_empty());
    if let Some(dir) = var("RLCNN_CACHE_DIR") {
        return Some(PathBuf::from(dir));
    }
    if let Some(dir) = var("XDG_CACHE_HOME") {
        return Some(Path::new(&dir).join("rlcnn"));
    }
    var("HOME").map(|home| Path::new(&home).join(".cache").join("rlcnn"))
}

/// FNV-1a, enough to name a cache entry (not a security boundary).
fn fnv1a(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The cache key: the adapter and driver, the model's architecture and
/// shapes, the precision, the criterion and batch, and a hash of every
/// kernel's source (a changed kernel is measured again).
fn cache_key(ctx: &GpuContext, weights: &ModelWeights, precision: Precision, batch: u32) -> String {
    let a = &ctx.adapter;
    let sources: String = ShaderFile::all()
        .iter()
        .map(|f| f.source_with(ctx.native_f16))
        .collect();
    // The model's layers and shapes as Debug prints them: stable within a
    // version, which the key also names.
    let model = format!("{:?}", weights.model);
    format!(
        "rlcnn {} | {} | {} {} | {} {} | model {:016x} | {} | batch {batch} | kernels {:016x}",
        env!("CARGO_PKG_VERSION"),
        a.name,
        a.backend,
        a.device_type,
        a.driver,
        a.driver_info,
        fnv1a(&model),
        precision.as_str(),
        fnv1a(&sources),
    )
}

/// Windows to time on: fixed pseudo-random values, so every variant and
/// every run sees the same work (both leaves included).
fn timing_windows(n: u32) -> Vec<Window> {
    let mut rng = SplitMix64::new(0x005e_ed0f_c4a1);
    (0..n)
        .map(|_| {
            let values = (0..WINDOW_VALUES)
                .map(|_| rng.uniform_in(-1.0, 1.0) as f32)
                .collect();
            Window::from_values(values).expect("a whole window")
        })
        .collect()
}

fn read_cached(file: &Path, key: &str) -> Option<VariantPick> {
    let text = std::fs::read_to_string(file).ok()?;
    let pick: VariantPick = serde_json::from_str(&text).ok()?;
    (pick.key == key && pick.variant().is_some()).then_some(pick)
}

/// Stores `pick` unless an entry is already there (another process may
/// have measured the same key meanwhile: its choice is kept, so every
/// engine on the key runs the same kernels); returns the entry that holds.
/// Written to a temporary file and linked into place, so a reader never
/// sees half a file. A cache that cannot be written is not an error.
fn store(file: &Path, pick: &VariantPick) -> Option<VariantPick> {
    let dir = file.parent()?;
    std::fs::create_dir_all(dir).ok()?;
    let text = serde_json::to_string_pretty(pick).ok()?;
    let tmp = tempfile::NamedTempFile::new_in(dir).ok()?;
    std::fs::write(tmp.path(), text).ok()?;
    match std::fs::hard_link(tmp.path(), file) {
        Ok(()) => None,
        Err(_) => read_cached(file, &pick.key),
    }
}

impl GpuBackend {
    /// As [`GpuBackend::with_precision`], with the kernel variant chosen by
    /// measuring (see the module docs), or read from the cache when this
    /// adapter, driver, model and precision were measured before. Returns
    /// the engine and what the pick found.
    ///
    /// ```no_run
    /// # fn main() -> rlcnn::Result<()> {
    /// use std::sync::Arc;
    /// use rlcnn::backend::gpu::{AdapterRequest, GpuBackend, GpuContext};
    /// use rlcnn::backend::Precision;
    /// let ctx = GpuContext::new(&AdapterRequest::default())?;
    /// let weights = rlcnn::ModelWeights::load("weights/rlcnn-case1.f16.safetensors")?;
    /// let (engine, pick) = GpuBackend::with_measured_kernels(ctx, &weights, 256, Precision::F32)?;
    /// println!("{} kernels ({} pick)", pick.chosen, pick.criterion);
    /// # drop(engine);
    /// # Ok(())
    /// # }
    /// ```
    pub fn with_measured_kernels(
        ctx: Arc<GpuContext>,
        weights: &ModelWeights,
        max_batch: u32,
        precision: Precision,
    ) -> Result<(Self, VariantPick)> {
        let dir = cache_dir();
        Self::with_measured_kernels_cached_in(ctx, weights, max_batch, precision, dir.as_deref())
    }

    /// [`GpuBackend::with_measured_kernels`] with the cache in `cache`
    /// (`None`: measure every time, store nothing).
    pub fn with_measured_kernels_cached_in(
        ctx: Arc<GpuContext>,
        weights: &ModelWeights,
        max_batch: u32,
        precision: Precision,
        cache: Option<&Path>,
    ) -> Result<(Self, VariantPick)> {
        let latency = max_batch <= WIDE_SMALL_MAX_BATCH;
        let batch = pick_batch(max_batch);
        let key = cache_key(&ctx, weights, precision, batch);
        let file = cache.map(|d| d.join(format!("kernels-{:016x}.json", fnv1a(&key))));
        if let Some(mut pick) = file.as_deref().and_then(|f| read_cached(f, &key)) {
            let variant = pick.variant().expect("checked when read");
            if ctx.check_variant(variant).is_ok() {
                pick.from_cache = true;
                pick.cache_file = file;
                let engine =
                    Self::with_kernel_variant(ctx, weights, max_batch, precision, variant)?;
                return Ok((engine, pick));
            }
        }
        let windows = timing_windows(batch);
        let mut timings = Vec::new();
        let mut best: Option<(f64, GpuBackend)> = None;
        for variant in ctx.runnable_variants() {
            let engine =
                Self::with_kernel_variant(ctx.clone(), weights, max_batch, precision, variant)?;
            // The first run pays for first-use costs; it is not timed.
            engine.infer(&windows[..1])?;
            let mut batch_1 = Vec::with_capacity(BATCH_1_RUNS);
            for _ in 0..BATCH_1_RUNS {
                let start = Instant::now();
                engine.infer(&windows[..1])?;
                batch_1.push(start.elapsed().as_secs_f64() * 1e3);
            }
            batch_1.sort_by(f64::total_cmp);
            let start = Instant::now();
            engine.infer(&windows)?;
            let batch_ms = start.elapsed().as_secs_f64() * 1e3;
            let batch_1_ms = batch_1[BATCH_1_RUNS / 2];
            let score = if latency {
                batch_1_ms
            } else {
                batch_ms / batch as f64
            };
            timings.push(VariantTiming {
                variant: variant.as_str().into(),
                batch_1_ms,
                batch_ms,
                batch,
            });
            if best.as_ref().is_none_or(|(s, _)| score < *s) {
                best = Some((score, engine));
            }
        }
        let (_, mut engine) = best.expect("tiled runs on every adapter");
        let mut pick = VariantPick {
            chosen: engine.kernel_variant().as_str().into(),
            criterion: if latency { "latency" } else { "throughput" }.into(),
            timings,
            key,
            from_cache: false,
            cache_file: file.clone(),
        };
        if let Some(held) = file.as_deref().and_then(|f| store(f, &pick)) {
            // Another process stored its choice first: run that one.
            let variant = held.variant().expect("checked when read");
            if variant != engine.kernel_variant() && ctx.check_variant(variant).is_ok() {
                engine = Self::with_kernel_variant(ctx, weights, max_batch, precision, variant)?;
            }
            pick = VariantPick {
                from_cache: true,
                cache_file: file,
                ..held
            };
        }
        Ok((engine, pick))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pick_batch_stays_between_1_and_32() {
        assert_eq!(pick_batch(0), 1);
        assert_eq!(pick_batch(4), 4);
        assert_eq!(pick_batch(256), 32);
    }

    #[test]
    fn a_cache_entry_is_written_once_and_a_second_writer_gets_the_first() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("sub").join("kernels-test.json");
        let first = VariantPick {
            chosen: "tiled".into(),
            criterion: "throughput".into(),
            timings: vec![],
            key: "k".into(),
            from_cache: false,
            cache_file: None,
        };
        assert_eq!(store(&file, &first), None, "the first writer's entry holds");
        let second = VariantPick {
            chosen: "wide".into(),
            ..first.clone()
        };
        let held = store(&file, &second).expect("the first entry is returned");
        assert_eq!(held.chosen, "tiled");
        assert_eq!(read_cached(&file, "k").unwrap().chosen, "tiled");
        // Another key, or a garbled file, is no entry.
        assert!(read_cached(&file, "other").is_none());
        std::fs::write(&file, "{ not json").unwrap();
        assert!(read_cached(&file, "k").is_none());
        // No temporary files are left beside it.
        let left: Vec<_> = std::fs::read_dir(file.parent().unwrap()).unwrap().collect();
        assert_eq!(left.len(), 1);
    }
}
