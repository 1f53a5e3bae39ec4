//! A naive f64 recurrent layer, forward and backpropagation through time,
//! in PyTorch's layouts and with no shape fixed: what the fast path is
//! checked against, itself checked against finite differences.

use crate::core::model::RecurrentCell;

/// One direction: `w_ih` `[rows][input]`, `w_hh` `[rows][hidden]`, biases `[rows]`.
#[derive(Clone, Debug)]
pub struct Direction {
    pub reverse: bool,
    pub w_ih: Vec<f64>,
    pub w_hh: Vec<f64>,
    pub b_ih: Vec<f64>,
    pub b_hh: Vec<f64>,
}

/// A layer's sizes and weights.
#[derive(Clone, Debug)]
pub struct Layer {
    pub cell: RecurrentCell,
    pub steps: usize,
    pub input: usize,
    pub hidden: usize,
    pub directions: Vec<Direction>,
}

fn sig(v: f64) -> f64 {
    1.0 / (1.0 + (-v).exp())
}

/// `m` `[rows][cols]` times `v`.
fn matvec(m: &[f64], v: &[f64]) -> Vec<f64> {
    m.chunks_exact(v.len())
        .map(|row| row.iter().zip(v).map(|(a, b)| a * b).sum())
        .collect()
}

/// What one step of one direction computed.
struct Step {
    t: usize,
    h_prev: Vec<f64>,
    c_prev: Vec<f64>,
    /// LSTM i, f, g, o; GRU r, z, n.
    gates: Vec<Vec<f64>>,
    /// GRU: `W_hn·h + b_hn`.
    h_n: Vec<f64>,
    c: Vec<f64>,
}

impl Layer {
    fn run(&self, dir: &Direction, x: &[f64]) -> (Vec<f64>, Vec<Step>) {
        let hd = self.hidden;
        let mut h = vec![0.0; hd];
        let mut c = vec![0.0; hd];
        let mut trace = Vec::new();
        for s in 0..self.steps {
            let t = if dir.reverse { self.steps - 1 - s } else { s };
            let xt = &x[t * self.input..(t + 1) * self.input];
            let ax: Vec<f64> = matvec(&dir.w_ih, xt)
                .iter()
                .zip(&dir.b_ih)
                .map(|(a, b)| a + b)
                .collect();
            let ah: Vec<f64> = matvec(&dir.w_hh, &h)
                .iter()
                .zip(&dir.b_hh)
                .map(|(a, b)| a + b)
                .collect();
            let block = |v: &[f64], k: usize| v[k * hd..(k + 1) * hd].to_vec();
            let (h_prev, c_prev) = (h.clone(), c.clone());
            let (gates, h_n) = match self.cell {
                RecurrentCell::Lstm => {
                    let a: Vec<f64> = ax.iter().zip(&ah).map(|(a, b)| a + b).collect();
                    let i: Vec<f64> = block(&a, 0).into_iter().map(sig).collect();
                    let f: Vec<f64> = block(&a, 1).into_iter().map(sig).collect();
                    let g: Vec<f64> = block(&a, 2).into_iter().map(f64::tanh).collect();
                    let o: Vec<f64> = block(&a, 3).into_iter().map(sig).collect();
                    for j in 0..hd {
                        c[j] = f[j] * c[j] + i[j] * g[j];
                        h[j] = o[j] * c[j].tanh();
                    }
                    (vec![i, f, g, o], Vec::new())
                }
                RecurrentCell::Gru => {
                    let r: Vec<f64> = (0..hd).map(|j| sig(ax[j] + ah[j])).collect();
                    let z: Vec<f64> = (0..hd).map(|j| sig(ax[hd + j] + ah[hd + j])).collect();
                    let h_n = block(&ah, 2);
                    let n: Vec<f64> = (0..hd)
                        .map(|j| (ax[2 * hd + j] + r[j] * h_n[j]).tanh())
                        .collect();
                    for j in 0..hd {
                        h[j] = (1.0 - z[j]) * n[j] + z[j] * h[j];
                    }
                    (vec![r, z, n], h_n)
                }
            };
            trace.push(Step {
                t,
                h_prev,
                c_prev,
                gates,
                h_n,
                c: c.clone(),
            });
        }
        (h, trace)
    }

    /// One window's output: each direction's last hidden state, forward first.
    pub fn forward(&self, x: &[f64]) -> Vec<f64> {
        self.directions
            .iter()
            .flat_map(|d| self.run(d, x).0)
            .collect()
    }

    /// One window's gradients of `Σ out · d_out`: per direction
    /// `[w_ih, w_hh, b_ih, b_hh]`, then d(input).
    pub fn backward(&self, x: &[f64], d_out: &[f64]) -> (Vec<[Vec<f64>; 4]>, Vec<f64>) {
        let (hd, input) = (self.hidden, self.input);
        let rows = self.cell.gates() * hd;
        let mut dx = vec![0.0; x.len()];
        let mut grads = Vec::new();
        for (k, dir) in self.directions.iter().enumerate() {
            let (_, trace) = self.run(dir, x);
            let mut g = [
                vec![0.0; rows * input],
                vec![0.0; rows * hd],
                vec![0.0; rows],
                vec![0.0; rows],
            ];
            let mut dh = d_out[k * hd..(k + 1) * hd].to_vec();
            let mut dc = vec![0.0; hd];
            for step in trace.iter().rev() {
                let (mut da_x, mut da_h) = (vec![0.0; rows], vec![0.0; rows]);
                let mut dh_prev = vec![0.0; hd];
                match self.cell {
                    RecurrentCell::Lstm => {
                        let [i, f, gg, o] = [0, 1, 2, 3].map(|q| &step.gates[q]);
                        for j in 0..hd {
                            let tc = step.c[j].tanh();
                            let d_c = dc[j] + dh[j] * o[j] * (1.0 - tc * tc);
                            let d = [
                                d_c * gg[j] * i[j] * (1.0 - i[j]),
                                d_c * step.c_prev[j] * f[j] * (1.0 - f[j]),
                                d_c * i[j] * (1.0 - gg[j] * gg[j]),
                                dh[j] * tc * o[j] * (1.0 - o[j]),
                            ];
                            for (q, v) in d.into_iter().enumerate() {
                                da_x[q * hd + j] = v;
                                da_h[q * hd + j] = v;
                            }
                            dc[j] = d_c * f[j];
                        }
                    }
                    RecurrentCell::Gru => {
                        let [r, z, n] = [0, 1, 2].map(|q| &step.gates[q]);
                        for j in 0..hd {
                            let d_n = dh[j] * (1.0 - z[j]) * (1.0 - n[j] * n[j]);
                            let d_r = d_n * step.h_n[j] * r[j] * (1.0 - r[j]);
                            let d_z = dh[j] * (step.h_prev[j] - n[j]) * z[j] * (1.0 - z[j]);
                            da_x[j] = d_r;
                            da_x[hd + j] = d_z;
                            da_x[2 * hd + j] = d_n;
                            da_h[j] = d_r;
                            da_h[hd + j] = d_z;
                            da_h[2 * hd + j] = d_n * r[j];
                            dh_prev[j] = dh[j] * z[j];
                        }
                    }
                }
                let xt = &x[step.t * input..(step.t + 1) * input];
                for q in 0..rows {
                    for i in 0..input {
                        g[0][q * input + i] += da_x[q] * xt[i];
                        dx[step.t * input + i] += da_x[q] * dir.w_ih[q * input + i];
                    }
                    for j in 0..hd {
                        g[1][q * hd + j] += da_h[q] * step.h_prev[j];
                        dh_prev[j] += da_h[q] * dir.w_hh[q * hd + j];
                    }
                    g[2][q] += da_x[q];
                    g[3][q] += da_h[q];
                }
                dh = dh_prev;
            }
            grads.push(g);
        }
        (grads, dx)
    }
}
