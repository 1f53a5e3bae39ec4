//! Running a built engine: uploading a batch, encoding its launches
//! (host-sized root and routing, then the leaves from the routing kernel's
//! indirect arguments), submitting, reading the results back; and the same
//! with one timestamp pair per launch for profiling.

use crate::backend::{Backend, BatchOutputsMut, OutputShape, NO_LEAF};
use crate::core::window::{Window, WINDOW_VALUES};
use crate::error::{Error, Result};

use super::build::Step;
use super::engine::GpuBackend;
use super::plan::Cost;
use super::timing::PassTimer;

/// One kernel's device time in a profiled batch.
#[derive(Clone, Debug, serde::Serialize)]
pub struct KernelTime {
    /// The kernel step's label.
    pub label: String,
    /// Windows it ran on (a leaf's share of the batch).
    pub windows: u32,
    /// Its time, milliseconds.
    pub ms: f64,
    /// Its arithmetic rate, GFLOP/s.
    pub gflop_s: f64,
    /// Weight bytes read / time, counting each weight once.
    pub weight_gb_s: f64,
    /// The workgroups it was dispatched with (x, y, z): for a leaf, read
    /// back from the indirect arguments the routing kernel wrote.
    pub workgroups: [u32; 3],
    /// Invocations launched: workgroups × the kernel's workgroup size (an
    /// occupancy figure: how much of a large GPU the launch can fill).
    pub invocations: u64,
}

/// One kernel launch of a batch.
struct Launch<'a> {
    step: &'a Step,
    /// Offset of its indirect dispatch arguments; `None`: sized on the host.
    indirect: Option<u64>,
    /// The leaf it belongs to, if any.
    leaf: Option<usize>,
}

impl GpuBackend {
    /// Every kernel launch of a batch of `windows`, in order, with its label.
    pub fn step_labels(&self, windows: u32) -> Vec<String> {
        self.launches(windows)
            .map(|l| l.step.label.clone())
            .collect()
    }

    /// Uploads the windows laid back to back in `windows` as they are.
    fn upload(&self, windows: &[f32]) {
        let n = (windows.len() / WINDOW_VALUES) as u32;
        let queue = &self.ctx.queue;
        queue.write_buffer(&self.buffers.input, 0, bytemuck::cast_slice(windows));
        queue.write_buffer(
            &self.buffers.batch_info,
            0,
            bytemuck::cast_slice(&[n, 0, 0, 0]),
        );
    }

    /// Every launch of a batch of `n` windows in order, with where its
    /// workgroup count comes from: `None` for the host (root, routing),
    /// `Some(offset)` for the indirect arguments the routing kernel wrote
    /// (leaves; every leaf step has a slot, used or not).
    fn launches(&self, n: u32) -> impl Iterator<Item = Launch<'_>> + Clone + '_ {
        let host = self
            .root
            .iter()
            .chain(self.route.iter())
            .map(|step| Launch {
                step,
                indirect: None,
                leaf: None,
            });
        let leaves = self
            .leaves
            .iter()
            .enumerate()
            .flat_map(|(leaf, steps)| steps.iter().map(move |step| (leaf, step)))
            .enumerate()
            .map(|(slot, (leaf, step))| Launch {
                step,
                indirect: Some(slot as u64 * 12),
                leaf: Some(leaf),
            });
        // An iterator, not a vector: encoding a batch allocates nothing here.
        host.chain(leaves)
            .filter(move |l| l.step.batches.contains(&n))
    }

    /// Records one batch of `n` windows: two passes (host-sized, then
    /// indirect), or with a timer one timed pass per launch.
    fn encode(&self, encoder: &mut wgpu::CommandEncoder, n: u32, timer: Option<&PassTimer>) {
        let record = |pass: &mut wgpu::ComputePass<'_>, launch: &Launch<'_>| match launch.indirect {
            None => launch.step.dispatch(&self.pipelines, pass, n),
            Some(offset) => launch.step.dispatch_indirect(
                &self.pipelines,
                pass,
                &self.buffers.dispatch_args,
                offset,
            ),
        };
        let launches = self.launches(n);
        match timer {
            Some(t) => {
                for (i, launch) in launches.enumerate() {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(&launch.step.label),
                        timestamp_writes: Some(t.writes(i as u32)),
                    });
                    record(&mut pass, &launch);
                }
            }
            None => {
                for (label, indirect_pass) in [("root", false), ("leaves", true)] {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(label),
                        timestamp_writes: None,
                    });
                    for launch in launches
                        .clone()
                        .filter(|l| l.indirect.is_some() == indirect_pass)
                    {
                        record(&mut pass, &launch);
                    }
                }
            }
        }
    }

    /// Device time of every kernel for one batch (at most `max_batch`
    /// windows), from timestamp queries; `None` when the adapter has none.
    pub fn profile(&self, windows: &[Window]) -> Result<Option<Vec<KernelTime>>> {
        if windows.is_empty() || windows.len() > self.max_batch as usize {
            return Err(Error::InvalidArgument(format!(
                "profiling takes 1 to {} windows, got {}",
                self.max_batch,
                windows.len()
            )));
        }
        let n = windows.len() as u32;
        let launches: Vec<Launch<'_>> = self.launches(n).collect();
        let Some(timer) = PassTimer::new(&self.ctx, launches.len() as u32) else {
            return Ok(None);
        };
        let values: Vec<f32> = windows.iter().flat_map(|w| w.values()).copied().collect();
        let _guard = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        self.ctx.checked("profiling a batch", || {
            self.upload(&values);
            let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
            self.encode(&mut encoder, n, Some(&timer));
            timer.resolve(&mut encoder);
            self.ctx.queue.submit([encoder.finish()]);
            self.ctx.wait("profiling a batch")?;
            let ms = timer.read_ms(&self.ctx)?;
            let info_bytes = self.buffers.batch_info.size();
            let info: Vec<u32> =
                bytemuck::cast_slice(&self.ctx.read_back(&self.buffers.batch_info, info_bytes)?)
                    .to_vec();
            let args_bytes = self.buffers.dispatch_args.size();
            let indirect: Vec<u32> = bytemuck::cast_slice(
                &self
                    .ctx
                    .read_back(&self.buffers.dispatch_args, args_bytes)?,
            )
            .to_vec();
            Ok(Some(
                launches
                    .iter()
                    .zip(ms)
                    .map(|(launch, ms)| {
                        let step = launch.step;
                        let windows = match launch.leaf {
                            None => n,
                            Some(leaf) => info[1 + leaf],
                        };
                        let s = ms / 1e3;
                        let workgroups = match launch.indirect {
                            None => {
                                let (x, y, z) = step.size.workgroups(n);
                                [x, y, z]
                            }
                            Some(offset) => {
                                let i = offset as usize / 4;
                                [indirect[i], indirect[i + 1], indirect[i + 2]]
                            }
                        };
                        let invocations = workgroups.iter().map(|&w| w as u64).product::<u64>()
                            * step.kernel.workgroup_invocations() as u64;
                        KernelTime {
                            workgroups,
                            invocations,
                            label: step.label.clone(),
                            windows,
                            ms,
                            gflop_s: (step.cost.flops_per_window * windows as u64) as f64 / s / 1e9,
                            weight_gb_s: if windows > 0 {
                                step.cost.weight_bytes as f64 / s / 1e9
                            } else {
                                0.0
                            },
                        }
                    })
                    .collect(),
            ))
        })
    }

    /// FLOPs and weight bytes of one inference: the root plus one leaf
    /// (the first; leaves differ only in their last layer's size).
    pub fn inference_cost(&self) -> Cost {
        // A layer with a small- and a large-batch step counts once.
        let sum = |steps: &[Step]| {
            steps
                .iter()
                .filter(|s| s.batches.contains(&1))
                .fold(Cost::default(), |a, s| Cost {
                    flops_per_window: a.flops_per_window + s.cost.flops_per_window,
                    weight_bytes: a.weight_bytes + s.cost.weight_bytes,
                })
        };
        let (root, leaf) = (
            sum(&self.root),
            self.leaves.first().map(|l| sum(l)).unwrap_or_default(),
        );
        Cost {
            flops_per_window: root.flops_per_window + leaf.flops_per_window,
            weight_bytes: root.weight_bytes + leaf.weight_bytes,
        }
    }

    /// The adapter's streaming-copy bandwidth and FMA rate, measured now.
    pub fn ceilings(&self) -> Result<super::ceiling::Ceilings> {
        let _guard = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        super::ceiling::measure(&self.ctx, &self.pipelines)
    }

    /// One batch's fixed cost with no kernel in it: a window uploaded, one
    /// submission copying one result row to the read-back buffer, the wait,
    /// the mapping and the read: what every batch pays before any compute
    /// (the `bench` line "fixed overhead").
    pub fn round_trip(&self) -> Result<()> {
        let _guard = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        self.ctx.checked_without_scopes("an empty round trip", || {
            static ZERO_WINDOW: [f32; WINDOW_VALUES] = [0.0; WINDOW_VALUES];
            self.upload(&ZERO_WINDOW);
            let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
            let bytes = self.results.stride as u64 * 4;
            let staging = &self.buffers.staging[0];
            encoder.copy_buffer_to_buffer(&self.buffers.results, 0, staging, 0, bytes);
            self.ctx.queue.submit([encoder.finish()]);
            self.ctx.map_and_read(staging, bytes).map(|_| ())
        })
    }

    /// Uploads and submits one chunk (whole windows, back to back), its
    /// results copied to read-back buffer `slot`; returns the submission to
    /// wait for.
    fn submit_chunk(&self, windows: &[f32], slot: usize) -> wgpu::SubmissionIndex {
        let n = (windows.len() / WINDOW_VALUES) as u32;
        self.upload(windows);
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        self.encode(&mut encoder, n, None);
        let bytes = n as u64 * self.results.stride as u64 * 4;
        let staging = &self.buffers.staging[slot];
        encoder.copy_buffer_to_buffer(&self.buffers.results, 0, staging, 0, bytes);
        self.ctx.queue.submit([encoder.finish()])
    }

    /// Decodes a submitted chunk's results into `out` (its windows), once
    /// its submission (not the ones after it) is done, straight from the
    /// mapped read-back buffer. Each window's row
    /// ([`ResultLayout`](super::params::ResultLayout)) holds
    /// the root's probabilities from slot 0, for two-stage models then the
    /// leaf's and which leaf ran, and the logits in the same order from the
    /// logit offset. A leaf with fewer classes than the largest leaves the
    /// entries beyond its own as 0.0.
    fn collect_chunk(&self, chunk: SubmittedChunk, out: BatchOutputsMut<'_>) -> Result<()> {
        let layout = self.results;
        let stride = layout.stride as usize;
        let bytes = chunk.windows as u64 * stride as u64 * 4;
        let (r, l) = (self.shape.root_values, self.shape.leaf_values);
        let two_stage = self.shape.is_two_stage();
        let logits = layout.logit_offset as usize;
        let (leaf_at, leaf_slot) = (layout.leaf_offset as usize, layout.leaf_slot as usize);
        self.ctx.map_and_read_with(
            &self.buffers.staging[chunk.slot],
            bytes,
            Some(chunk.submission),
            |raw| {
                let results: &[f32] = bytemuck::cast_slice(raw);
                for (i, row) in results.chunks_exact(stride).enumerate() {
                    out.root_probabilities[i * r..][..r].copy_from_slice(&row[..r]);
                    out.root_logits[i * r..][..r].copy_from_slice(&row[logits..logits + r]);
                    if two_stage {
                        let leaf = row[leaf_slot] as u32;
                        out.leaf_ran[i] = leaf;
                        let classes = self.leaf_classes.get(leaf as usize).map_or(0, |&c| c);
                        let probabilities = &mut out.leaf_probabilities[i * l..][..l];
                        probabilities[..classes].copy_from_slice(&row[leaf_at..leaf_at + classes]);
                        probabilities[classes..].fill(0.0);
                        let leaf_logits = &mut out.leaf_logits[i * l..][..l];
                        let from = logits + leaf_at;
                        leaf_logits[..classes].copy_from_slice(&row[from..from + classes]);
                        leaf_logits[classes..].fill(0.0);
                    } else {
                        out.leaf_ran[i] = NO_LEAF;
                    }
                }
            },
        )
    }

    /// Every chunk, pipelined: chunk k + 1 is uploaded and submitted before
    /// chunk k's results are waited for, mapped and decoded, so the device
    /// runs one chunk while the host reads the one before. The queue runs
    /// submissions in order, so the shared input, activation and routing
    /// buffers are never overwritten under a chunk that still needs them
    /// (`write_buffer` lands in queue order too); only the read-back buffer
    /// is doubled.
    fn run_pipelined(&self, windows: &[f32], out: BatchOutputsMut<'_>) -> Result<()> {
        let mut rest = out;
        let mut in_flight: Option<(SubmittedChunk, BatchOutputsMut<'_>)> = None;
        let chunk_values = self.max_batch as usize * WINDOW_VALUES;
        for (k, chunk) in windows.chunks(chunk_values).enumerate() {
            let slot = k % 2;
            let count = chunk.len() / WINDOW_VALUES;
            let (mine, tail) = std::mem::take(&mut rest).split_at(count, &self.shape);
            rest = tail;
            let submitted = SubmittedChunk {
                submission: self.submit_chunk(chunk, slot),
                slot,
                windows: count as u32,
            };
            if let Some((previous, its_out)) = in_flight.replace((submitted, mine)) {
                self.collect_chunk(previous, its_out)?;
            }
        }
        if let Some((last, its_out)) = in_flight {
            self.collect_chunk(last, its_out)?;
        }
        Ok(())
    }
}

/// A chunk whose submission may still be running.
struct SubmittedChunk {
    submission: wgpu::SubmissionIndex,
    /// Which read-back buffer its results go to.
    slot: usize,
    windows: u32,
}

impl Backend for GpuBackend {
    fn describe(&self) -> String {
        format!(
            "gpu: {} (max batch {}, {} dense weights, {} kernels)",
            self.ctx.adapter,
            self.max_batch,
            self.precision.as_str(),
            self.kernels.as_str()
        )
    }

    fn output_shape(&self) -> OutputShape {
        self.shape
    }

    fn run(&self, windows: &[f32], out: BatchOutputsMut<'_>) -> Result<()> {
        if out.check(&self.shape, windows)? == 0 {
            return Ok(());
        }
        let _guard = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        self.ctx
            .checked_without_scopes("scoring a batch", || self.run_pipelined(windows, out))
    }
}
