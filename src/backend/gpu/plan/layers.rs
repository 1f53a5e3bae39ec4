//! One layer each: the host-side weight preparation and parameter block
//! of every kernel step (the engine's lowering and the single-kernel tests
//! both call these).

use crate::backend::lowering::{
    fold_into_conv, pack_f16, quantize_int8_rows, HeadActivation, Precision,
};
use crate::core::model::{
    recurrent_tensor_names, BatchNorm, Conv2d, Dense, MapShape, MaxPool, Recurrent,
};
use crate::error::{Error, Result};

use super::super::params::*;
use super::super::shaders::Kernel;
use super::stage::StageLowering;
use super::steps::{Binding, Cost, HeadTarget, Loc, PlannedStep, PreparedTensor};

impl StageLowering<'_> {
    /// A convolution, with the batch norm `(scale, shift, name)` folded into
    /// its weights and bias, an optional ReLU and an optional 2×2 / 2 max
    /// pool (`pool`, see [`fusable_pool`](crate::backend::lowering::fusable_pool))
    /// in its store.
    #[allow(clippy::too_many_arguments)]
    pub fn conv2d(
        &mut self,
        conv: &Conv2d,
        input: MapShape,
        weight: &[f32],
        bias: &[f32],
        folded_batch_norm: Option<(&[f32], &[f32], &str)>,
        relu: bool,
        pool: Option<&MaxPool>,
        variant: KernelVariant,
        (from, to): (Loc, Loc),
    ) -> PlannedStep {
        let o = conv.output_shape(input).expect("validated");
        let pooled = pool.map(|p| (p.output_shape(o), p.padding_before(o)));
        let params = Conv2dParams {
            in_channels: conv.in_channels as u32,
            height: input.height as u32,
            width: input.width as u32,
            out_channels: conv.out_channels as u32,
            kernel: conv.kernel as u32,
            padding: conv.padding as u32,
            out_height: o.height as u32,
            out_width: o.width as u32,
            batch_slot: self.batch_slot,
            gather_offset: self.gather(from),
            relu: relu as u32,
            pool: pooled.is_some() as u32,
            pooled_height: pooled.map_or(0, |(m, _)| m.height as u32),
            pooled_width: pooled.map_or(0, |(m, _)| m.width as u32),
            pool_pad_top: pooled.map_or(0, |(_, (top, _))| top as u32),
            pool_pad_left: pooled.map_or(0, |(_, (_, left))| left as u32),
            k_slices: 1,
            _pad: [0; 3],
        };
        let (weight, bias, what) = match folded_batch_norm {
            Some((scale, shift, name)) => {
                let (w, b) = fold_into_conv(weight, bias, scale, shift);
                (w, b, format!(", {name} folded"))
            }
            None => (weight.to_vec(), bias.to_vec(), String::new()),
        };
        let reordered =
            conv_weight_out_last(&weight, conv.out_channels, conv.in_channels, conv.kernel);
        let base = self.label(&conv.name);
        let w = PreparedTensor::f32(format!("{base}.weight ([in][k][k][out]{what})"), &reordered);
        let weight_bytes = w.bytes();
        let w = self.add(w);
        let b = self.add(PreparedTensor::f32(format!("{base}.bias{what}"), &bias));
        let groups =
            conv_position_groups(o.height, o.width, pooled.map(|(m, _)| (m.height, m.width)));
        let per_window = conv_invocations_per_window(o.channels, groups, variant);
        let mut step = self.step(
            variant.conv_kernel(),
            base,
            &params,
            &[
                Binding::BatchInfo,
                Binding::Indices,
                Binding::Activation(from),
                w,
                b,
                Binding::Activation(to),
            ],
            DispatchSize::Elementwise { per_window },
            Binding::Activation(to),
        );
        step.cost = Cost {
            flops_per_window: conv.flops(o),
            weight_bytes,
        };
        step
    }

    /// Batch norm as the affine map `x · scale + shift` per channel, in
    /// place, optionally with ReLU.
    pub fn batch_norm(
        &mut self,
        bn: &BatchNorm,
        shape: MapShape,
        scale: &[f32],
        shift: &[f32],
        relu: bool,
        at: Loc,
    ) -> PlannedStep {
        let params = BatchNormParams {
            channels: bn.channels as u32,
            plane: (shape.height * shape.width) as u32,
            batch_slot: self.batch_slot,
            relu: relu as u32,
        };
        let base = self.label(&bn.name);
        let scale = self.add(PreparedTensor::f32(format!("{base} scale"), scale));
        let shift = self.add(PreparedTensor::f32(format!("{base} shift"), shift));
        self.step(
            Kernel::BatchNorm,
            base,
            &params,
            &[Binding::BatchInfo, scale, shift, Binding::Activation(at)],
            DispatchSize::Elementwise {
                per_window: shape.len() as u32,
            },
            Binding::Activation(at),
        )
    }

    /// ReLU in place over `per_window` values per window.
    pub fn relu(&mut self, name: &str, per_window: u32, at: Loc) -> PlannedStep {
        let params = ActivationParams::relu(per_window, self.batch_slot);
        self.step(
            Kernel::Relu,
            self.label(name),
            &params,
            &[Binding::BatchInfo, Binding::Activation(at)],
            DispatchSize::Elementwise { per_window },
            Binding::Activation(at),
        )
    }

    /// The max-pool step.
    pub fn max_pool(
        &mut self,
        name: &str,
        pool: &MaxPool,
        input: MapShape,
        (from, to): (Loc, Loc),
    ) -> PlannedStep {
        let o = pool.output_shape(input);
        let (pad_top, pad_left) = pool.padding_before(input);
        let params = MaxPoolParams {
            channels: input.channels as u32,
            height: input.height as u32,
            width: input.width as u32,
            out_height: o.height as u32,
            out_width: o.width as u32,
            size: pool.size as u32,
            stride: pool.stride as u32,
            pad_top: pad_top as u32,
            pad_left: pad_left as u32,
            batch_slot: self.batch_slot,
            _pad: [0; 2],
        };
        self.step(
            Kernel::MaxPool,
            self.label(name),
            &params,
            &[
                Binding::BatchInfo,
                Binding::Activation(from),
                Binding::Activation(to),
            ],
            DispatchSize::Elementwise {
                per_window: o.len() as u32,
            },
            Binding::Activation(to),
        )
    }

    /// One step per direction over `steps` time steps; `directions` holds
    /// each direction's `[w_ih, w_hh, b_ih, b_hh]`, forward first. The rows
    /// written are padded to whole vec4s with zeros.
    pub fn recurrent(
        &mut self,
        r: &Recurrent,
        steps: usize,
        directions: &[[&[f32]; 4]],
        (from, to): (Loc, Loc),
    ) -> Result<Vec<PlannedStep>> {
        if r.hidden > RECURRENT_MAX_HIDDEN {
            return Err(Error::InvalidArgument(format!(
                "{}: the GPU recurrent kernel holds at most {RECURRENT_MAX_HIDDEN} hidden units, got {}",
                self.label(&r.name),
                r.hidden
            )));
        }
        let mut out = Vec::new();
        for (&reverse, tensors) in r.directions().iter().zip(directions) {
            let params = RecurrentParams::direction(
                steps,
                r.input_size,
                r.cell,
                r.hidden,
                directions.len(),
                reverse,
                self.batch_slot,
                self.gather(from),
            );
            let label = self.label(&format!(
                "{}{}",
                r.name,
                if reverse { ".reverse" } else { "" }
            ));
            let names = recurrent_tensor_names(reverse);
            let mut weight_bytes = 0;
            let bound: Vec<Binding> = tensors
                .iter()
                .zip(&names)
                .map(|(t, n)| {
                    weight_bytes += t.len() as u64 * 4;
                    self.add(PreparedTensor::f32(
                        format!("{}.{n}", self.label(&r.name)),
                        t,
                    ))
                })
                .collect();
            let mut step = self.step(
                Kernel::Recurrent,
                label,
                &params,
                &[
                    Binding::BatchInfo,
                    Binding::Indices,
                    Binding::Activation(from),
                    bound[0],
                    bound[1],
                    bound[2],
                    bound[3],
                    Binding::Activation(to),
                ],
                DispatchSize::WorkgroupPerWindow,
                Binding::Activation(to),
            );
            step.cost = Cost {
                flops_per_window: 2 * (steps * r.gate_rows() * (r.input_size + r.hidden)) as u64,
                weight_bytes,
            };
            out.push(step);
        }
        Ok(out)
    }

    /// A dense layer reading rows of `in_stride` values (a recurrent layer
    /// pads its rows to whole vec4s; the weights get matching zero columns),
    /// with a ReLU in its store when `relu`, its weights stored in
    /// `precision`, run by the `variant` kernel.
    #[allow(clippy::too_many_arguments)]
    pub fn dense(
        &mut self,
        dense: &Dense,
        in_stride: usize,
        (weight, bias): (&[f32], &[f32]),
        relu: bool,
        precision: Precision,
        variant: KernelVariant,
        (from, to): (Loc, Loc),
    ) -> Result<PlannedStep> {
        let base = self.label(&dense.name);
        if !in_stride.is_multiple_of(4) {
            return Err(Error::InvalidArgument(format!(
                "{base}: the GPU dense kernel needs in_features divisible by 4, got {}",
                dense.in_features
            )));
        }
        let params = DenseParams {
            in_features: in_stride as u32,
            out_features: dense.out_features as u32,
            batch_slot: self.batch_slot,
            relu: relu as u32,
            splits: 1,
            _pad: [0; 3],
        };
        let padded: Vec<f32>;
        let weight = if in_stride == dense.in_features {
            weight
        } else {
            padded = weight
                .chunks_exact(dense.in_features)
                .flat_map(|row| {
                    row.iter()
                        .copied()
                        .chain(std::iter::repeat_n(0.0, in_stride - dense.in_features))
                })
                .collect();
            &padded
        };
        let label = format!("{base}.weight ({})", precision.as_str());
        let prepared = match precision {
            Precision::F32 => vec![PreparedTensor::f32(label, weight)],
            Precision::F16 => vec![PreparedTensor::u32(label, pack_f16(weight))],
            Precision::Int8 => {
                let (packed, row_max) = quantize_int8_rows(weight, in_stride);
                vec![
                    PreparedTensor::u32(label, packed),
                    PreparedTensor::f32(format!("{base}.weight row scales"), &row_max),
                ]
            }
        };
        let weight_bytes = prepared.iter().map(PreparedTensor::bytes).sum();
        let ids: Vec<Binding> = prepared.into_iter().map(|t| self.add(t)).collect();
        let b = self.add(PreparedTensor::f32(format!("{base}.bias"), bias));
        let mut bound = vec![
            Binding::BatchInfo,
            Binding::Activation(from),
            ids[0],
            b,
            Binding::Activation(to),
        ];
        bound.extend(ids.get(1));
        let rows = dense.out_features as u32;
        // The `Wide` variants' steps derive from the tiled one
        // (`wide_dense_steps`).
        let (kernel, size) = match variant {
            KernelVariant::Subgroup8 => (
                Kernel::DenseSubgroup(precision),
                DispatchSize::DenseSubgroup { rows },
            ),
            _ => (Kernel::Dense(precision), DispatchSize::Dense { rows }),
        };
        let mut step = self.step(kernel, base, &params, &bound, size, Binding::Activation(to));
        step.cost = Cost {
            flops_per_window: dense.flops(),
            weight_bytes,
        };
        Ok(step)
    }

    /// The head after a dense layer: the sigmoid or softmax of its outputs
    /// (probabilities) and the outputs themselves (logits) into the
    /// results, at `target`.
    pub fn head(
        &mut self,
        dense: &Dense,
        activation: HeadActivation,
        target: HeadTarget,
        at: Loc,
    ) -> PlannedStep {
        let (kernel, name) = match activation {
            HeadActivation::Sigmoid => (Kernel::SigmoidHead, "sigmoid"),
            HeadActivation::Softmax => (Kernel::SoftmaxHead, "softmax"),
        };
        let params = ActivationParams {
            per_window: dense.out_features as u32,
            batch_slot: self.batch_slot,
            scatter_offset: target.scatter_offset,
            result_offset: target.result_offset,
            leaf_slot: target.leaf_slot,
            leaf_id: target.leaf_id,
            result_stride: target.result_stride,
            logit_offset: target.logit_offset,
        };
        self.step(
            kernel,
            self.label(&format!("{}.{name}", dense.name)),
            &params,
            &[
                Binding::BatchInfo,
                Binding::Indices,
                Binding::Activation(at),
                Binding::Results,
            ],
            DispatchSize::Elementwise { per_window: 1 },
            Binding::Results,
        )
    }
}
