//! Metrics on hand-made confusion matrices, checked against figures worked
//! out by hand.

use approx::assert_relative_eq;
use rlcnn::research::metrics::{Confusion, Evaluation};
use rlcnn::Region;

#[test]
fn precision_recall_and_f_score_of_a_hand_made_matrix() {
    // truth \ predicted: 0   1   2
    //            0:      5   1   0
    //            1:      2   3   1
    //            2:      0   0   4
    let mut c = Confusion::new(3);
    for (t, p, n) in [
        (0, 0, 5),
        (0, 1, 1),
        (1, 0, 2),
        (1, 1, 3),
        (1, 2, 1),
        (2, 2, 4),
    ] {
        for _ in 0..n {
            c.add(t, p);
        }
    }
    assert_eq!(c.total(), 16);
    assert_relative_eq!(c.accuracy(), 12.0 / 16.0);
    assert_relative_eq!(c.precision(0), 5.0 / 7.0);
    assert_relative_eq!(c.recall(0), 5.0 / 6.0);
    assert_relative_eq!(
        c.f_score(0),
        2.0 * (5.0 / 7.0) * (5.0 / 6.0) / (5.0 / 7.0 + 5.0 / 6.0)
    );
    assert_relative_eq!(c.precision(2), 0.8);
    assert_relative_eq!(c.recall(2), 1.0);
    assert_relative_eq!(c.f_score(2), 2.0 * 0.8 / 1.8);
    // A class never predicted and never present: all zero, no NaN.
    let empty = Confusion::new(2);
    assert_eq!((empty.accuracy(), empty.f_score(1)), (0.0, 0.0));
}

#[test]
fn halves_follow_from_regions() {
    let r = |n: usize| Region::from_index(n - 1).unwrap();
    // R1→R1, R1→R2 (right half, wrong region), R2→R5 (wrong half), R6→R6.
    let e = Evaluation::from_pairs([(r(1), r(1)), (r(1), r(2)), (r(2), r(5)), (r(6), r(6))]);
    assert_eq!(e.windows, 4);
    assert_relative_eq!(e.accuracy, 0.5);
    assert_eq!(e.halves.counts, vec![vec![2, 1], vec![0, 1]]);
    assert_relative_eq!(
        e.half_f_score[0],
        2.0 * 1.0 * (2.0 / 3.0) / (1.0 + 2.0 / 3.0)
    );
    assert_relative_eq!(e.half_f_score[1], 2.0 * 0.5 * 1.0 / 1.5);
    assert_relative_eq!(e.region_f_score[0], 2.0 * 1.0 * 0.5 / 1.5);
    assert_eq!(e.region_f_score[1], 0.0, "R2 predicted once, wrongly");
    assert_eq!(e.region_f_score[5], 1.0);
    let md = e.to_markdown("t");
    assert!(md.contains("accuracy over 8 regions **50.00%**"), "{md}");
    assert!(md.contains("| **R1** | 1 | 1 | 0 |"), "{md}");
}
