//! An independent f64 model of the convolution blocks for the tests:
//! channels-first, plain loops, any input size and channel counts, the
//! textbook backward pass (checked against finite differences).
#![allow(clippy::needless_range_loop)] // index loops mirror the formulas

/// The block's shapes.
#[derive(Clone, Copy)]
pub(super) struct Shape {
    pub h: usize,
    pub w: usize,
    pub c1: usize,
    pub c2: usize,
    pub batch_norm: bool,
    pub eps: f64,
}

/// Parameters (PyTorch layouts) and running statistics, in f64.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Params {
    pub w1: Vec<f64>,
    pub b1: Vec<f64>,
    pub g1: Vec<f64>,
    pub be1: Vec<f64>,
    pub rm1: Vec<f64>,
    pub rv1: Vec<f64>,
    pub w2: Vec<f64>,
    pub b2: Vec<f64>,
    pub g2: Vec<f64>,
    pub be2: Vec<f64>,
    pub rm2: Vec<f64>,
    pub rv2: Vec<f64>,
}

/// Gradients of the loss.
#[derive(Clone, Debug)]
pub(super) struct Grads {
    pub w1: Vec<f64>,
    pub b1: Vec<f64>,
    pub g1: Vec<f64>,
    pub be1: Vec<f64>,
    pub w2: Vec<f64>,
    pub b2: Vec<f64>,
    pub g2: Vec<f64>,
    pub be2: Vec<f64>,
    pub x: Vec<f64>,
}

/// One feature map batch `[n][c][h][w]`.
#[derive(Clone)]
struct Map {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f64>,
}

impl Map {
    fn zeros(n: usize, c: usize, h: usize, w: usize) -> Map {
        Map {
            n,
            c,
            h,
            w,
            v: vec![0.0; n * c * h * w],
        }
    }
    fn at(&self, n: usize, c: usize, y: usize, x: usize) -> usize {
        ((n * self.c + c) * self.h + y) * self.w + x
    }
}

/// What the backward pass needs from the forward one.
pub(super) struct Cache {
    x: Map,
    /// Per block: conv output, normalized value, its 1/σ, post-ReLU, pooled.
    blocks: [Block; 2],
    dropped: Map,
    mask: Option<Vec<f64>>,
}

struct Block {
    xhat: Map,
    invstd: Vec<f64>,
    relu: Map,
}

fn conv(x: &Map, w: &[f64], b: &[f64], cout: usize) -> Map {
    let mut z = Map::zeros(x.n, cout, x.h, x.w);
    for n in 0..x.n {
        for o in 0..cout {
            for y in 0..x.h {
                for xx in 0..x.w {
                    let mut s = b[o];
                    for i in 0..x.c {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (yy, xi) = (y + ky, xx + kx);
                                if yy >= 1 && yy <= x.h && xi >= 1 && xi <= x.w {
                                    s += w[((o * x.c + i) * 3 + ky) * 3 + kx]
                                        * x.v[x.at(n, i, yy - 1, xi - 1)];
                                }
                            }
                        }
                    }
                    let at = z.at(n, o, y, xx);
                    z.v[at] = s;
                }
            }
        }
    }
    z
}

/// (d input, d weight, d bias) of `conv` for `dz`.
fn conv_backward(x: &Map, w: &[f64], dz: &Map) -> (Map, Vec<f64>, Vec<f64>) {
    let mut dx = Map::zeros(x.n, x.c, x.h, x.w);
    let mut dw = vec![0.0; w.len()];
    let mut db = vec![0.0; dz.c];
    for n in 0..x.n {
        for o in 0..dz.c {
            for y in 0..x.h {
                for xx in 0..x.w {
                    let g = dz.v[dz.at(n, o, y, xx)];
                    db[o] += g;
                    for i in 0..x.c {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (yy, xi) = (y + ky, xx + kx);
                                if yy >= 1 && yy <= x.h && xi >= 1 && xi <= x.w {
                                    let wi = ((o * x.c + i) * 3 + ky) * 3 + kx;
                                    let xa = x.at(n, i, yy - 1, xi - 1);
                                    dw[wi] += g * x.v[xa];
                                    dx.v[xa] += g * w[wi];
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    (dx, dw, db)
}

/// The 'same' 2 × 2 / 2 pool (the padding, after the map, never wins) and
/// each output's first maximal input, row-major.
fn pool(a: &Map) -> (Map, Vec<usize>) {
    let (h, w) = (a.h.div_ceil(2), a.w.div_ceil(2));
    let mut p = Map::zeros(a.n, a.c, h, w);
    let mut arg = vec![0; p.v.len()];
    for n in 0..a.n {
        for c in 0..a.c {
            for y in 0..h {
                for x in 0..w {
                    let mut best = (f64::NEG_INFINITY, 0);
                    for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        let (yy, xx) = (2 * y + dy, 2 * x + dx);
                        if yy < a.h && xx < a.w {
                            let i = a.at(n, c, yy, xx);
                            if a.v[i] > best.0 {
                                best = (a.v[i], i);
                            }
                        }
                    }
                    let o = p.at(n, c, y, x);
                    p.v[o] = best.0;
                    arg[o] = best.1;
                }
            }
        }
    }
    (p, arg)
}

/// Batch norm (batch statistics in training, else the running ones),
/// updating the running statistics in training.
#[allow(clippy::too_many_arguments)]
fn norm(
    z: &Map,
    on: bool,
    training: bool,
    g: &[f64],
    b: &[f64],
    rm: &mut [f64],
    rv: &mut [f64],
    eps: f64,
) -> (Map, Map, Vec<f64>) {
    let mut xhat = z.clone();
    let mut y = z.clone();
    let mut invstd = vec![1.0; z.c];
    if !on {
        return (y, xhat, invstd);
    }
    let m = (z.n * z.h * z.w) as f64;
    for c in 0..z.c {
        let idx: Vec<usize> = (0..z.n)
            .flat_map(|n| (0..z.h * z.w).map(move |i| (n * z.c + c) * z.h * z.w + i))
            .collect();
        let (mean, var) = if training {
            let mean = idx.iter().map(|&i| z.v[i]).sum::<f64>() / m;
            let var = idx.iter().map(|&i| (z.v[i] - mean).powi(2)).sum::<f64>() / m;
            rm[c] = 0.9 * rm[c] + 0.1 * mean;
            rv[c] = 0.9 * rv[c] + 0.1 * var * m / (m - 1.0);
            (mean, var)
        } else {
            (rm[c], rv[c])
        };
        invstd[c] = 1.0 / (var + eps).sqrt();
        for &i in &idx {
            xhat.v[i] = (z.v[i] - mean) * invstd[c];
            y.v[i] = xhat.v[i] * g[c] + b[c];
        }
    }
    (y, xhat, invstd)
}

/// (dz, dγ, dβ) of training-mode batch norm for `dy`.
fn norm_backward(dy: &Map, blk: &Block, g: &[f64], on: bool) -> (Map, Vec<f64>, Vec<f64>) {
    if !on {
        return (dy.clone(), vec![0.0; dy.c], vec![0.0; dy.c]);
    }
    let m = (dy.n * dy.h * dy.w) as f64;
    let mut dz = dy.clone();
    let (mut dg, mut db) = (vec![0.0; dy.c], vec![0.0; dy.c]);
    for c in 0..dy.c {
        let idx: Vec<usize> = (0..dy.n)
            .flat_map(|n| (0..dy.h * dy.w).map(move |i| (n * dy.c + c) * dy.h * dy.w + i))
            .collect();
        db[c] = idx.iter().map(|&i| dy.v[i]).sum();
        dg[c] = idx.iter().map(|&i| dy.v[i] * blk.xhat.v[i]).sum();
        for &i in &idx {
            dz.v[i] = g[c] * blk.invstd[c] * (dy.v[i] - db[c] / m - blk.xhat.v[i] * dg[c] / m);
        }
    }
    (dz, dg, db)
}

/// Forward over `batch` windows `[h][w]`; `mask` (`[n][c1][h/2][w/2]`,
/// each 0 or 1/keep) is dropout in training. Returns the flattened output
/// `[n][c2 · h/4 · w/4]`; in training, running statistics are updated.
pub(super) fn forward(
    s: &Shape,
    p: &mut Params,
    x: &[f64],
    batch: usize,
    mask: Option<&[f64]>,
    training: bool,
) -> (Vec<f64>, Cache) {
    let x = Map {
        n: batch,
        c: 1,
        h: s.h,
        w: s.w,
        v: x.to_vec(),
    };
    let z1 = conv(&x, &p.w1, &p.b1, s.c1);
    let (y1, xhat1, inv1) = norm(
        &z1,
        s.batch_norm,
        training,
        &p.g1,
        &p.be1,
        &mut p.rm1,
        &mut p.rv1,
        s.eps,
    );
    let mut a1 = y1;
    a1.v.iter_mut().for_each(|v| *v = v.max(0.0));
    let (mut d1, _) = pool(&a1);
    if let Some(m) = mask {
        d1.v.iter_mut().zip(m).for_each(|(v, m)| *v *= m);
    }
    let z2 = conv(&d1, &p.w2, &p.b2, s.c2);
    let (y2, xhat2, inv2) = norm(
        &z2,
        s.batch_norm,
        training,
        &p.g2,
        &p.be2,
        &mut p.rm2,
        &mut p.rv2,
        s.eps,
    );
    let mut a2 = y2;
    a2.v.iter_mut().for_each(|v| *v = v.max(0.0));
    let (p2, _) = pool(&a2);
    let cache = Cache {
        x,
        blocks: [
            Block {
                xhat: xhat1,
                invstd: inv1,
                relu: a1,
            },
            Block {
                xhat: xhat2,
                invstd: inv2,
                relu: a2,
            },
        ],
        dropped: d1,
        mask: mask.map(<[f64]>::to_vec),
    };
    (p2.v, cache)
}

/// Back through ReLU and the pool: d(loss)/d(norm output).
fn pool_relu_backward(blk: &Block, dp: &[f64]) -> Map {
    let (_, arg) = pool(&blk.relu);
    let mut dy = Map::zeros(blk.relu.n, blk.relu.c, blk.relu.h, blk.relu.w);
    for (o, &i) in arg.iter().enumerate() {
        if blk.relu.v[i] > 0.0 {
            dy.v[i] += dp[o];
        }
    }
    dy
}

/// The gradients for d(loss)/d(output) `dout` after a training forward pass.
pub(super) fn backward(s: &Shape, p: &Params, cache: &Cache, dout: &[f64]) -> Grads {
    let [b1, b2] = &cache.blocks;
    let dy2 = pool_relu_backward(b2, dout);
    let (dz2, g2, be2) = norm_backward(&dy2, b2, &p.g2, s.batch_norm);
    let (mut dd1, w2, bias2) = conv_backward(&cache.dropped, &p.w2, &dz2);
    if let Some(m) = &cache.mask {
        dd1.v.iter_mut().zip(m).for_each(|(v, m)| *v *= m);
    }
    let dy1 = pool_relu_backward(b1, &dd1.v);
    let (dz1, g1, be1) = norm_backward(&dy1, b1, &p.g1, s.batch_norm);
    let (dx, w1, bias1) = conv_backward(&cache.x, &p.w1, &dz1);
    Grads {
        w1,
        b1: bias1,
        g1,
        be1,
        w2,
        b2: bias2,
        g2,
        be2,
        x: dx.v,
    }
}
