//! The recurrent layer's internal layouts: its sizes, and one direction's
//! weights packed for the register tile.
//!
//! Internally every cell has four gate blocks of `padded` rows (the hidden
//! units rounded up to whole vectors; the padding units stay exactly 0):
//! LSTM i, f, g, o; GRU r, z and n in two blocks, its input side
//! (`W_in·x + b_in`) and its hidden side (`W_hn·h + b_hn`), which the cell
//! needs apart for `r ⊙ (…)`. So one tile call per panel gives a step's
//! gate sums from the row `[x_t | h]`, and one gate-gradient row serves
//! both the input-side and the hidden-side weights.

use crate::backend::cpu::kernels::PANEL;
use crate::core::model::RecurrentCell;

/// The cell's loops run over whole vectors of this many units.
pub(super) const LANES: usize = 16;

/// Internal gate blocks, both cells.
const BLOCKS: usize = 4;

/// A layer's sizes.
#[derive(Clone, Copy, Debug)]
pub(super) struct Dims {
    pub cell: RecurrentCell,
    pub steps: usize,
    pub input: usize,
    pub hidden: usize,
    /// `hidden` rounded up to a multiple of [`LANES`].
    pub padded: usize,
    /// Internal gate rows, `4 · padded`.
    pub rows: usize,
    /// Panels of [`PANEL`] rows covering `rows`.
    pub panels: usize,
    /// Panels of [`PANEL`] hidden units covering `padded`.
    pub hidden_panels: usize,
}

impl Dims {
    pub fn new(cell: RecurrentCell, steps: usize, input: usize, hidden: usize) -> Dims {
        let padded = hidden.div_ceil(LANES) * LANES;
        let rows = BLOCKS * padded;
        Dims {
            cell,
            steps,
            input,
            hidden,
            padded,
            rows,
            panels: rows.div_ceil(PANEL),
            hidden_panels: padded.div_ceil(PANEL),
        }
    }

    /// PyTorch's gate rows, `gates · hidden`.
    pub fn gate_rows(&self) -> usize {
        self.cell.gates() * self.hidden
    }

    /// The internal row PyTorch's gate row `g` adds to on the input side.
    pub fn input_row(&self, g: usize) -> usize {
        (g / self.hidden) * self.padded + g % self.hidden
    }

    /// The internal row PyTorch's gate row `g` adds to on the hidden side
    /// (GRU's n: the fourth block).
    pub fn hidden_row(&self, g: usize) -> usize {
        let block = match (self.cell, g / self.hidden) {
            (RecurrentCell::Gru, 2) => 3,
            (_, q) => q,
        };
        block * self.padded + g % self.hidden
    }

    /// Values kept per window and step: LSTM i, f, g, o, c, tanh(c); GRU
    /// r, z, n, `W_hn·h + b_hn` and the previous h; `padded` each.
    pub fn kept(&self) -> usize {
        match self.cell {
            RecurrentCell::Lstm => 6 * self.padded,
            RecurrentCell::Gru => 5 * self.padded,
        }
    }

    /// Gate-gradient values per window, `[panel][time][PANEL]`.
    pub fn gate_grad_len(&self) -> usize {
        self.panels * self.steps * PANEL
    }

    /// The time a direction reads at its `s`-th step.
    pub fn time(&self, reverse: bool, s: usize) -> usize {
        if reverse {
            self.steps - 1 - s
        } else {
            s
        }
    }
}

/// One direction's weights in the tile's layouts, refreshed from the
/// parameters before every forward pass.
#[derive(Default)]
pub(super) struct Packed {
    /// `[W_ih | W_hh]ᵀ` by panel of internal rows: `[panel][input +
    /// hidden][PANEL]`, the tile's block for the row `[x_t | h]`.
    pub w: Vec<f32>,
    /// Both biases on their internal rows, what each step's sums start from.
    pub b: Vec<f32>,
    /// `W_hh` on the hidden side's internal rows, by hidden-unit panel,
    /// for `dh = dA · W_hh`: `[hidden panel][row][PANEL]`.
    pub w_back: Vec<f32>,
}

impl Packed {
    /// From PyTorch's layouts: `w_ih` `[gate rows][input]`, `w_hh` `[gate rows][hidden]`.
    pub fn fill(&mut self, d: &Dims, w_ih: &[f32], w_hh: &[f32], b_ih: &[f32], b_hh: &[f32]) {
        let (input, hidden, kc) = (d.input, d.hidden, d.input + d.hidden);
        let reset = |v: &mut Vec<f32>, len: usize| {
            v.clear();
            v.resize(len, 0.0);
        };
        reset(&mut self.w, d.panels * kc * PANEL);
        reset(&mut self.b, d.panels * PANEL);
        reset(&mut self.w_back, d.hidden_panels * d.rows * PANEL);
        for g in 0..d.gate_rows() {
            let (xr, hr) = (d.input_row(g), d.hidden_row(g));
            for i in 0..input {
                self.w[((xr / PANEL) * kc + i) * PANEL + xr % PANEL] = w_ih[g * input + i];
            }
            for k in 0..hidden {
                let w = w_hh[g * hidden + k];
                self.w[((hr / PANEL) * kc + input + k) * PANEL + hr % PANEL] = w;
                self.w_back[((k / PANEL) * d.rows + hr) * PANEL + k % PANEL] = w;
            }
            self.b[xr] += b_ih[g];
            self.b[hr] += b_hh[g];
        }
    }
}
