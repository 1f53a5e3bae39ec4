//! The paper's own figures (its data, its hardware), printed beside ours.

use crate::core::model::Architecture;

/// Table 5 of the paper: zero-shot accuracy (%) of each model on cases 1–5,
/// in [`Architecture::ALL`]'s order (RL-CNN, DCNN, BN-DCNN, LSTM, BiLSTM,
/// GRU, BiGRU).
pub const TABLE_5: [[f64; 7]; 5] = [
    [85.33, 76.04, 77.62, 72.04, 72.37, 75.04, 75.24],
    [79.89, 71.08, 78.48, 63.26, 63.37, 65.87, 66.04],
    [82.96, 74.42, 77.72, 74.88, 74.02, 67.25, 64.80],
    [86.75, 72.37, 78.98, 68.06, 71.60, 68.61, 68.70],
    [76.08, 66.80, 73.23, 62.99, 66.52, 64.71, 65.70],
];

/// The paper's Tables 6 and 7 (it does not say which case): F-score (%) of
/// R1…R8, then U and L, for the three models it gives.
pub const TABLES_6_7: [(Architecture, [f64; 10]); 3] = [
    (
        Architecture::RlCnn,
        [
            92.97, 91.09, 98.09, 70.29, 73.93, 76.39, 74.03, 95.63, 94.53, 93.60,
        ],
    ),
    (
        Architecture::BnDcnn,
        [
            96.11, 91.62, 98.83, 36.00, 48.45, 73.47, 57.89, 93.18, 89.43, 89.39,
        ],
    ),
    (
        Architecture::Gru,
        [
            90.60, 90.32, 98.55, 22.76, 27.37, 53.31, 46.06, 88.82, 87.37, 88.07,
        ],
    ),
];

fn column(architecture: Architecture) -> usize {
    Architecture::ALL
        .iter()
        .position(|&a| a == architecture)
        .expect("ALL lists every architecture")
}

/// The paper's Table 5 accuracy (a fraction) of `architecture` on `case`.
pub fn accuracy(architecture: Architecture, case: usize) -> Option<f64> {
    let row = TABLE_5.get(case.checked_sub(1)?)?;
    Some(row[column(architecture)] / 100.0)
}

/// The paper's mean of cases 1–5 for `architecture` (a fraction).
pub fn mean_accuracy(architecture: Architecture) -> f64 {
    let c = column(architecture);
    TABLE_5.iter().map(|row| row[c]).sum::<f64>() / TABLE_5.len() as f64 / 100.0
}

/// The paper's F-score (a fraction) of region `region` (0-based, R1…R8)
/// for `architecture`, where it gives one.
pub fn region_f_score(architecture: Architecture, region: usize) -> Option<f64> {
    (region < 8).then_some(())?;
    TABLES_6_7
        .iter()
        .find(|(a, _)| *a == architecture)
        .map(|(_, f)| f[region] / 100.0)
}

/// The paper's F-score (a fraction) of half `half` (0 = U, 1 = L).
pub fn half_f_score(architecture: Architecture, half: usize) -> Option<f64> {
    (half < 2).then_some(())?;
    TABLES_6_7
        .iter()
        .find(|(a, _)| *a == architecture)
        .map(|(_, f)| f[8 + half] / 100.0)
}
