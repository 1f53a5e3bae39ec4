//! The CPU reference layers against small hand-computed cases and a second,
//! deliberately naive formulation (explicit padding arrays).

mod common;

use approx::assert_relative_eq;
use rlcnn::backend::reference::ops;
use rlcnn::core::model::{same_pool_padding, MapShape};

fn shape(channels: usize, height: usize, width: usize) -> MapShape {
    MapShape {
        channels,
        height,
        width,
    }
}

#[test]
fn conv_same_padding_sums_the_neighbourhood() {
    let input: Vec<f64> = (1..=9).map(f64::from).collect();
    let (out, s) = ops::conv2d(&input, shape(1, 3, 3), &[1.0; 9], &[0.0], 1, 3, 1);
    assert_eq!(s, shape(1, 3, 3));
    assert_eq!(
        out,
        vec![12.0, 21.0, 16.0, 27.0, 45.0, 33.0, 24.0, 39.0, 28.0]
    );
}

#[test]
fn conv_shift_kernel_on_odd_sizes_reads_zero_padding() {
    // Kernel picking the right neighbour: out[y][x] = in[y][x+1], 0 past the edge.
    let mut kernel = [0.0f32; 9];
    kernel[5] = 1.0;
    let input: Vec<f64> = (0..15).map(f64::from).collect(); // 5 × 3
    let (out, _) = ops::conv2d(&input, shape(1, 5, 3), &kernel, &[0.5], 1, 3, 1);
    for y in 0..5 {
        for x in 0..3 {
            let expected = if x + 1 < 3 { input[y * 3 + x + 1] } else { 0.0 } + 0.5;
            assert_eq!(out[y * 3 + x], expected, "at ({y}, {x})");
        }
    }
}

/// Convolution written from the definition with an explicitly zero-padded copy.
fn naive_conv(input: &[f64], s: MapShape, w: &[f32], b: &[f32], cout: usize) -> Vec<f64> {
    let (hp, wp) = (s.height + 2, s.width + 2);
    let mut padded = vec![0.0; s.channels * hp * wp];
    for c in 0..s.channels {
        for y in 0..s.height {
            for x in 0..s.width {
                padded[(c * hp + y + 1) * wp + x + 1] = input[(c * s.height + y) * s.width + x];
            }
        }
    }
    let mut out = vec![0.0; cout * s.height * s.width];
    for co in 0..cout {
        for y in 0..s.height {
            for x in 0..s.width {
                let mut acc = b[co] as f64;
                for ci in 0..s.channels {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            acc += padded[(ci * hp + y + ky) * wp + x + kx]
                                * w[((co * s.channels + ci) * 3 + ky) * 3 + kx] as f64;
                        }
                    }
                }
                out[(co * s.height + y) * s.width + x] = acc;
            }
        }
    }
    out
}

#[test]
fn conv_matches_the_naive_definition_on_odd_shapes() {
    for (i, (cin, h, w, cout)) in [(1, 7, 5, 3), (2, 3, 1, 4), (3, 1, 1, 2), (4, 9, 6, 5)]
        .into_iter()
        .enumerate()
    {
        let s = shape(cin, h, w);
        let input = common::random_vec(s.len(), 10 + i as u64, -1.0, 1.0);
        let weight = common::random_f32(cout * cin * 9, 20 + i as u64, -1.0, 1.0);
        let bias = common::random_f32(cout, 30 + i as u64, -1.0, 1.0);
        let (out, out_shape) = ops::conv2d(&input, s, &weight, &bias, cout, 3, 1);
        assert_eq!(out_shape, shape(cout, h, w));
        let expected = naive_conv(&input, s, &weight, &bias, cout);
        for (a, b) in out.iter().zip(&expected) {
            assert_relative_eq!(a, b, epsilon = 1e-12, max_relative = 1e-12);
        }
    }
}

#[test]
fn same_pool_pads_only_at_the_end() {
    assert_eq!(same_pool_padding(400, 2, 2), (0, 0));
    assert_eq!(same_pool_padding(3, 2, 2), (0, 1));
    assert_eq!(same_pool_padding(1, 2, 2), (0, 1));
    assert_eq!(same_pool_padding(5, 3, 2), (1, 1));
}

#[test]
fn pool_next_to_padding_never_picks_the_pad() {
    // All negative: a zero pad would win if padding took part.
    let input: Vec<f64> = (1..=9).map(|v| -f64::from(v)).collect(); // 3 × 3
    let (out, s) = ops::max_pool_same(&input, shape(1, 3, 3), 2, 2);
    assert_eq!(s, shape(1, 2, 2));
    assert_eq!(out, vec![-1.0, -3.0, -7.0, -9.0]);
    // 200 × 3 → 100 × 2, as in the network: the last column pools one cell.
    let input = common::random_vec(2 * 200 * 3, 5, -3.0, -1.0);
    let (out, s) = ops::max_pool_same(&input, shape(2, 200, 3), 2, 2);
    assert_eq!(s, shape(2, 100, 2));
    for c in 0..2 {
        for y in 0..100 {
            let at = |yy: usize, xx: usize| input[(c * 200 + yy) * 3 + xx];
            assert_eq!(
                out[(c * 100 + y) * 2 + 1],
                at(2 * y, 2).max(at(2 * y + 1, 2))
            );
            let left = at(2 * y, 0)
                .max(at(2 * y, 1))
                .max(at(2 * y + 1, 0))
                .max(at(2 * y + 1, 1));
            assert_eq!(out[(c * 100 + y) * 2], left);
        }
    }
}

#[test]
fn batch_norm_eval_mode() {
    let mut x = vec![2.0, 1.0, 0.0, 5.0];
    ops::batch_norm(
        &mut x,
        shape(2, 1, 2),
        &[4.0, 1.0],
        &[0.5, -1.0],
        &[1.0, 0.0],
        &[3.0, 0.0],
        1.0,
    );
    assert_eq!(x, vec![2.5, 0.5, -1.0, 4.0]);
}

#[test]
fn dense_over_a_batch() {
    let w = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]; // [3, 2]
    let x = [1.0, -1.0, 0.5, 2.0]; // batch of 2
    let y = ops::dense(&x, 2, &w, &[0.5, 0.0, 0.0]);
    assert_eq!(y, vec![-0.5, -1.0, -1.0, 5.0, 9.5, 14.5]);
}

#[test]
fn activations() {
    let mut p = vec![0.0, 3f64.ln(), 0.0, 0.0];
    ops::softmax(&mut p, 2);
    assert_relative_eq!(p[0], 0.25, epsilon = 1e-15);
    assert_relative_eq!(p[1], 0.75, epsilon = 1e-15);
    assert_eq!(&p[2..], &[0.5, 0.5]);
    // Large logits do not overflow.
    let mut big = vec![1000.0, 0.0];
    ops::softmax(&mut big, 2);
    assert_eq!(big[0], 1.0);
    let mut s = vec![0.0, 1000.0, -1000.0];
    ops::sigmoid(&mut s);
    assert_eq!(s, vec![0.5, 1.0, 0.0]);
    let mut r = vec![-1.0, 2.0];
    ops::relu(&mut r);
    assert_eq!(r, vec![0.0, 2.0]);
}

fn sig(v: f64) -> f64 {
    1.0 / (1.0 + (-v).exp())
}

#[test]
fn lstm_steps_follow_the_gate_equations() {
    use rlcnn::core::model::RecurrentCell;
    // One hidden unit, one input; gate rows i, f, g, o.
    let w_ih = [0.5f32, -0.3, 0.8, 1.2];
    let w_hh = [0.2f32, 0.4, -0.6, 0.1];
    let b_ih = [0.1f32, 0.2, -0.1, 0.0];
    let b_hh = [0.0f32, 0.3, 0.05, -0.2];
    let w = ops::RecurrentWeights {
        w_ih: &w_ih,
        w_hh: &w_hh,
        b_ih: &b_ih,
        b_hh: &b_hh,
    };
    let xs = [1.0, -2.0];
    let (mut h, mut c) = (0.0f64, 0.0f64);
    for x in xs {
        let g =
            |k: usize| w_ih[k] as f64 * x + b_ih[k] as f64 + w_hh[k] as f64 * h + b_hh[k] as f64;
        c = sig(g(1)) * c + sig(g(0)) * g(2).tanh();
        h = sig(g(3)) * c.tanh();
    }
    let got = ops::recurrent(&xs, 1, RecurrentCell::Lstm, 1, w, false);
    assert_relative_eq!(got[0], h, epsilon = 1e-12);
    // Reverse reads the steps from the last to the first.
    let reversed = ops::recurrent(&[-2.0, 1.0], 1, RecurrentCell::Lstm, 1, w, false);
    let backward = ops::recurrent(&xs, 1, RecurrentCell::Lstm, 1, w, true);
    assert_eq!(reversed, backward);
    assert!((reversed[0] - got[0]).abs() > 1e-3, "order must matter");
}

#[test]
fn gru_candidate_gate_applies_r_to_the_recurrent_term_with_its_bias() {
    use rlcnn::core::model::RecurrentCell;
    // Gate rows r, z, n. From h = 0, b_hn still enters the candidate as r · b_hn.
    let w_ih = [0.7f32, -0.4, 0.9];
    let w_hh = [0.3f32, 0.5, -0.8];
    let b_ih = [0.0f32, 0.1, 0.2];
    let b_hh = [0.2f32, -0.1, 0.6];
    let w = ops::RecurrentWeights {
        w_ih: &w_ih,
        w_hh: &w_hh,
        b_ih: &b_ih,
        b_hh: &b_hh,
    };
    let xs = [0.5, 1.5, -1.0];
    let mut h = 0.0f64;
    for x in xs {
        let gx = |k: usize| w_ih[k] as f64 * x + b_ih[k] as f64;
        let gh = |k: usize| w_hh[k] as f64 * h + b_hh[k] as f64;
        let r = sig(gx(0) + gh(0));
        let z = sig(gx(1) + gh(1));
        let n = (gx(2) + r * gh(2)).tanh();
        h = (1.0 - z) * n + z * h;
    }
    let got = ops::recurrent(&xs, 1, RecurrentCell::Gru, 1, w, false);
    assert_relative_eq!(got[0], h, epsilon = 1e-12);
}
