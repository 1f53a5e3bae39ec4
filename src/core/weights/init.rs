//! Randomly initialized weights for tests and benchmarks (`rlcnn init-weights`).

use std::collections::BTreeMap;

use super::{Metadata, ModelWeights, Provenance, StorageDtype, Tensor};
use crate::core::layout::Layout;
use crate::core::model::{Architecture, Model};
use crate::core::rng::SplitMix64;

/// How to initialize.
#[derive(Clone, Copy, Debug)]
pub struct InitOptions {
    /// The generator's seed.
    pub seed: u64,
    /// Also randomize biases and batch-norm statistics (gamma, beta, mean, var),
    /// which He initialization leaves at 0/1; tests use this so every term of
    /// every layer matters.
    pub randomize_statistics: bool,
}

impl ModelWeights {
    /// He-normal initialization (weights ~ N(0, 2/fan_in)), marked `untrained`.
    /// Recurrent layers take PyTorch's initialization instead, weights and
    /// biases ~ U(−1/√hidden, 1/√hidden): He-normal on 6 inputs would
    /// saturate the gates from the first step.
    ///
    /// ```
    /// use rlcnn::core::model::Architecture;
    /// use rlcnn::core::weights::{InitOptions, ModelWeights};
    /// let w = ModelWeights::random(Architecture::RlCnn, InitOptions { seed: 1, randomize_statistics: false });
    /// assert!(w.metadata.provenance.untrained);
    /// ```
    pub fn random(architecture: Architecture, options: InitOptions) -> ModelWeights {
        Self::random_for_layout(architecture, &Layout::paper(), options)
            .expect("every architecture takes the paper's layout")
    }

    /// [`ModelWeights::random`] for a model over `layout` (its shape decides
    /// the tree, [`Model::for_shape`]); the layout is recorded in the
    /// metadata. Fails when the architecture cannot take the layout (one
    /// group for rl-cnn) or the layout is invalid.
    pub fn random_for_layout(
        architecture: Architecture,
        layout: &Layout,
        options: InitOptions,
    ) -> Result<ModelWeights, String> {
        layout.validate()?;
        let model = Model::for_shape(architecture, &layout.shape())?;
        let mut tensors = BTreeMap::new();
        let root_rng = SplitMix64::new(options.seed);
        let recurrent = model.recurrent_layers();
        for (i, spec) in model.stages().flat_map(|s| s.tensors()).enumerate() {
            // One stream per tensor: the values of a tensor do not depend on
            // which tensors come before it.
            let mut rng = root_rng.fork(i as u64);
            let n: usize = spec.shape.iter().product();
            let fan_in: usize = spec.shape[1..].iter().product::<usize>().max(1);
            let std = (2.0 / fan_in as f64).sqrt();
            let rand_stats = options.randomize_statistics;
            let recurrent_hidden = recurrent
                .iter()
                .find(|(prefix, _, _)| {
                    spec.name
                        .strip_prefix(prefix.as_str())
                        .is_some_and(|rest| rest.starts_with('.'))
                })
                .map(|(_, h, _)| *h);
            let data: Vec<f32> = if let Some(hidden) = recurrent_hidden {
                let bound = 1.0 / (hidden as f64).sqrt();
                (0..n)
                    .map(|_| rng.uniform_in(-bound, bound) as f32)
                    .collect()
            } else if spec.name.ends_with(".running_var") {
                (0..n)
                    .map(|_| {
                        if rand_stats {
                            rng.uniform_in(0.5, 2.0) as f32
                        } else {
                            1.0
                        }
                    })
                    .collect()
            } else if spec.name.contains(".bn") && spec.name.ends_with(".weight") {
                (0..n)
                    .map(|_| {
                        if rand_stats {
                            rng.uniform_in(0.5, 1.5) as f32
                        } else {
                            1.0
                        }
                    })
                    .collect()
            } else if spec.shape.len() == 1 {
                // Biases, BN beta and running mean.
                (0..n)
                    .map(|_| {
                        if rand_stats {
                            rng.uniform_in(-0.1, 0.1) as f32
                        } else {
                            0.0
                        }
                    })
                    .collect()
            } else {
                (0..n).map(|_| (rng.normal() * std) as f32).collect()
            };
            tensors.insert(
                spec.name,
                Tensor {
                    shape: spec.shape,
                    data,
                },
            );
        }
        Ok(ModelWeights {
            metadata: Metadata::paper_defaults(architecture, Provenance::untrained(options.seed))
                .with_layout(layout.clone()),
            model,
            stored_as: StorageDtype::F32,
            tensors,
        })
    }
}
