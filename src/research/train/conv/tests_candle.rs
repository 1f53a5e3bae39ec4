//! The fast block against the same block built from candle's ops (conv2d,
//! batch norm in training mode, ReLU, zero padding, the mask multiply) on
//! the same weights and dropout mask, gradients by candle's autograd.
//!
//! The pools are written as a reshape and two `max` reductions: candle
//! 0.11's `max_pool2d` backward scales a unique maximum's gradient by the
//! window's mean mask (¼ for a 2 × 2 pool) instead of passing it whole.

use candle_core::{Device, Tensor as CTensor, Var};
use candle_nn::ModuleT;

use super::tests::{block_layers, dropout_mask, loss_weights, random_tensors, random_windows, EPS};
use super::*;
use crate::core::rng::SplitMix64;

type CResult<T> = candle_core::Result<T>;

/// 2 × 2 / 2 max pool of `[n][c][h][w]` (h and w even).
fn pool(x: &CTensor) -> CResult<CTensor> {
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h / 2, 2, w / 2, 2))?.max(5)?.max(3)
}

struct CandleBlock {
    vars: BTreeMap<String, Var>,
    bns: Vec<(String, candle_nn::BatchNorm)>,
}

impl CandleBlock {
    fn new(tensors: &BTreeMap<String, Tensor>) -> CResult<Self> {
        let dev = Device::Cpu;
        let mut vars = BTreeMap::new();
        for (name, t) in tensors {
            if !name.contains("running") {
                vars.insert(
                    name.clone(),
                    Var::from_vec(t.data.clone(), t.shape.as_slice(), &dev)?,
                );
            }
        }
        let mut bns = Vec::new();
        for bn in ["bn1", "bn2"] {
            if let Some(rm) = tensors.get(&format!("{bn}.running_mean")) {
                let rv = &tensors[&format!("{bn}.running_var")];
                bns.push((
                    bn.to_string(),
                    candle_nn::BatchNorm::new(
                        C,
                        CTensor::from_vec(rm.data.clone(), C, &dev)?,
                        CTensor::from_vec(rv.data.clone(), C, &dev)?,
                        vars[&format!("{bn}.weight")].as_tensor().clone(),
                        vars[&format!("{bn}.bias")].as_tensor().clone(),
                        EPS,
                    )?,
                ));
            }
        }
        Ok(CandleBlock { vars, bns })
    }

    fn conv(&self, x: &CTensor, name: &str) -> CResult<CTensor> {
        let w = self.vars[&format!("{name}.weight")].as_tensor();
        let b = self.vars[&format!("{name}.bias")]
            .as_tensor()
            .reshape((1, C, 1, 1))?;
        x.conv2d(w, 1, 1, 1, 1)?.broadcast_add(&b)
    }

    fn norm(&self, x: CTensor, i: usize) -> CResult<CTensor> {
        match self.bns.get(i) {
            Some((_, bn)) => bn.forward_t(&x, true),
            None => Ok(x),
        }
    }

    fn forward(&self, x: &CTensor, mask: &CTensor) -> CResult<CTensor> {
        let a1 = self.norm(self.conv(x, "conv1")?, 0)?.relu()?;
        let dropped = (pool(&a1)? * mask)?;
        let a2 = self.norm(self.conv(&dropped, "conv2")?, 1)?.relu()?;
        pool(&a2.pad_with_zeros(3, 0, 1)?)?.flatten_from(1)
    }
}

#[test]
fn fast_path_matches_candle_on_the_real_shapes() -> CResult<()> {
    let dev = Device::Cpu;
    for (batch_norm, batch) in [(true, 4), (false, 3)] {
        let tensors = random_tensors(batch_norm, 41);
        let x = random_windows(batch, 42);
        let r = loss_weights(batch, 43);
        let seed = 44;

        let mut block = ConvFeatures::new(&block_layers(batch_norm), &tensors, EPS).unwrap();
        let mut rng = SplitMix64::new(seed);
        let mut out = Vec::new();
        let kernels = Kernels::best();
        block.forward(
            &mut Pass {
                kernels,
                training: Some(&mut rng),
            },
            &x,
            batch,
            &mut out,
        );
        block.backward(kernels, &r, batch, None);

        let oracle = CandleBlock::new(&tensors)?;
        let mask: Vec<f32> = dropout_mask(&SplitMix64::new(seed), batch)
            .iter()
            .map(|&m| m as f32)
            .collect();
        let mask = CTensor::from_vec(mask, (batch, C, H2, W2), &dev)?;
        let xt = CTensor::from_vec(x.clone(), (batch, 1, H1, W1), &dev)?;
        let want = oracle.forward(&xt, &mask)?;
        let rt = CTensor::from_vec(r.clone(), (batch, OUT), &dev)?;
        let grads = (&want * &rt)?.sum_all()?.backward()?;

        let f64s = |t: &CTensor| -> CResult<Vec<f64>> {
            Ok(t.flatten_all()?
                .to_vec1::<f32>()?
                .iter()
                .map(|&v| v as f64)
                .collect())
        };
        tests::assert_close("output", &out, &f64s(&want)?, 1e-4, 1e-5);
        let fast = block.tensors();
        let mut params = block.params_mut().into_iter();
        let mut names: Vec<&str> = vec!["conv1.weight", "conv1.bias"];
        if batch_norm {
            names.extend(["bn1.weight", "bn1.bias"]);
        }
        names.extend(["conv2.weight", "conv2.bias"]);
        if batch_norm {
            names.extend(["bn2.weight", "bn2.bias"]);
        }
        for name in names {
            let p = params.next().expect("a parameter per tensor");
            let g = grads
                .get(oracle.vars[name].as_tensor())
                .expect("a gradient");
            let g = f64s(g)?;
            if batch_norm && name.ends_with(".bias") && name.starts_with("conv") {
                // Batch norm cancels the bias: both are 0 up to rounding.
                let largest = p
                    .grad
                    .iter()
                    .chain(&g.iter().map(|&v| v as f32).collect::<Vec<_>>())
                    .fold(0.0f32, |m, v| m.max(v.abs()));
                assert!(largest < 1e-3, "{name}: {largest}");
                continue;
            }
            tests::assert_close(name, &p.grad, &g, 2e-3, 2e-4);
        }
        for (bn, candle_bn) in &oracle.bns {
            let mean = f64s(candle_bn.running_mean())?;
            let var = f64s(candle_bn.running_var())?;
            tests::assert_close(
                &format!("{bn}.running_mean"),
                &fast[&format!("{bn}.running_mean")].data,
                &mean,
                1e-5,
                1e-6,
            );
            tests::assert_close(
                &format!("{bn}.running_var"),
                &fast[&format!("{bn}.running_var")].data,
                &var,
                1e-5,
                1e-6,
            );
        }
        // candle's own max_pool2d, for the record.
        let a1 = oracle.norm(oracle.conv(&xt, "conv1")?, 0)?.relu()?;
        let _ = a1;
    }
    Ok(())
}
