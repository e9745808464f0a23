//! Exact two-objective hypervolume, normalised hypervolume (NH) and Pareto fronts.
//!
//! Both objectives are minimised (heat, trip rate). Non-finite points carry no information about
//! the front and are ignored everywhere in this module.

/// Points with both coordinates finite, in no particular order.
fn finite(points: &[[f64; 2]]) -> impl Iterator<Item = [f64; 2]> + '_ {
    points
        .iter()
        .copied()
        .filter(|p| p[0].is_finite() && p[1].is_finite())
}

/// Sorts by the first objective, ties by the second.
fn sort_lexicographic(points: &mut [[f64; 2]]) {
    points.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
}

/// Area of the region dominated by `points` and bounded above by `reference` (both objectives
/// minimised). Only points strictly better than the reference in both coordinates contribute;
/// order and duplicates do not matter.
pub fn hypervolume_2d(points: &[[f64; 2]], reference: [f64; 2]) -> f64 {
    let mut inside: Vec<[f64; 2]> = finite(points)
        .filter(|p| p[0] < reference[0] && p[1] < reference[1])
        .collect();
    sort_lexicographic(&mut inside);
    // Sweep in increasing first objective: each point that lowers the best second objective so
    // far adds the strip between its own level and the previous one.
    let mut level = reference[1];
    let mut area = 0.0;
    for p in inside {
        if p[1] < level {
            area += (reference[0] - p[0]) * (level - p[1]);
            level = p[1];
        }
    }
    area
}

/// Normalised hypervolume `NH = 100 · HV / box area`, with the box `[ideal, reference]`.
///
/// Convention: every point is first clipped (coordinate-wise) into the box, so a point beyond
/// the ideal point counts as the ideal point and a point worse than the reference in some
/// coordinate lands on the box's boundary and contributes nothing. NH is therefore in
/// `[0, 100]`, and 100 only if the ideal point itself is reached. A degenerate box (reference not
/// strictly above the ideal point in both coordinates, or non-finite) gives 0.
pub fn normalised_hypervolume(points: &[[f64; 2]], reference: [f64; 2], ideal: [f64; 2]) -> f64 {
    let width = reference[0] - ideal[0];
    let height = reference[1] - ideal[1];
    // The negated comparison also rejects NaN widths.
    if !(width > 0.0 && height > 0.0 && width.is_finite() && height.is_finite()) {
        return 0.0;
    }
    let clipped: Vec<[f64; 2]> = finite(points)
        .map(|p| {
            [
                p[0].clamp(ideal[0], reference[0]),
                p[1].clamp(ideal[1], reference[1]),
            ]
        })
        .collect();
    100.0 * hypervolume_2d(&clipped, reference) / (width * height)
}

/// The non-dominated subset of `points` (both objectives minimised), sorted by the first
/// objective, with duplicates removed.
pub fn pareto_front(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut sorted: Vec<[f64; 2]> = finite(points).collect();
    sort_lexicographic(&mut sorted);
    // After the sort a point is non-dominated exactly when its second objective is strictly
    // below every earlier one; an exact duplicate fails that test and is dropped.
    let mut front: Vec<[f64; 2]> = Vec::new();
    for p in sorted {
        match front.last() {
            Some(last) if p[1] >= last[1] => {}
            _ => front.push(p),
        }
    }
    front
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const REF: [f64; 2] = [10.0, 10.0];

    #[test]
    fn one_point_is_its_rectangle() {
        assert_eq!(hypervolume_2d(&[[4.0, 7.0]], REF), 6.0 * 3.0);
    }

    #[test]
    fn staircase_is_sum_of_steps() {
        // Three steps: union of [2,10]x[8,10], [5,10]x[4,10], [9,10]x[1,10].
        let pts = [[2.0, 8.0], [5.0, 4.0], [9.0, 1.0]];
        let expected = 8.0 * 2.0 + 5.0 * 4.0 + 1.0 * 3.0;
        assert_eq!(hypervolume_2d(&pts, REF), expected);
    }

    #[test]
    fn dominated_points_add_nothing() {
        let front = [[2.0, 8.0], [5.0, 4.0]];
        let with_dominated = [[2.0, 8.0], [6.0, 6.0], [5.0, 4.0], [5.0, 9.0], [2.0, 8.5]];
        assert_eq!(
            hypervolume_2d(&with_dominated, REF),
            hypervolume_2d(&front, REF)
        );
    }

    #[test]
    fn points_not_better_than_reference_add_nothing() {
        let pts = [[10.0, 1.0], [1.0, 10.0], [11.0, -5.0], [f64::NAN, 0.0]];
        assert_eq!(hypervolume_2d(&pts, REF), 0.0);
        assert_eq!(hypervolume_2d(&[], REF), 0.0);
    }

    #[test]
    fn order_and_duplicates_do_not_matter() {
        let pts = [[2.0, 8.0], [5.0, 4.0], [9.0, 1.0], [3.0, 9.0]];
        let base = hypervolume_2d(&pts, REF);
        let mut shuffled = vec![pts[3], pts[1], pts[1], pts[0], pts[2], pts[0]];
        assert_eq!(hypervolume_2d(&shuffled, REF), base);
        shuffled.reverse();
        assert_eq!(hypervolume_2d(&shuffled, REF), base);
    }

    #[test]
    fn normalised_clips_into_box() {
        let ideal = [0.0, 0.0];
        // Beyond the ideal point: the whole box.
        assert_eq!(normalised_hypervolume(&[[-1.0, -3.0]], REF, ideal), 100.0);
        // Better than ideal in one coordinate only: clipped to [0, 5] -> half the box.
        assert_eq!(normalised_hypervolume(&[[-7.0, 5.0]], REF, ideal), 50.0);
        // Worse than the reference in one coordinate: nothing.
        assert_eq!(normalised_hypervolume(&[[-7.0, 12.0]], REF, ideal), 0.0);
        // Inside the box: HV / area.
        let pts = [[2.0, 8.0], [5.0, 4.0]];
        let expected = 100.0 * (8.0 * 2.0 + 5.0 * 4.0) / 100.0;
        assert!((normalised_hypervolume(&pts, REF, ideal) - expected).abs() < 1e-12);
        // A shifted box: reference (3, 4), ideal (1, 2), point (2, 3) covers a quarter.
        assert!(
            (normalised_hypervolume(&[[2.0, 3.0]], [3.0, 4.0], [1.0, 2.0]) - 25.0).abs() < 1e-12
        );
        // Degenerate box.
        assert_eq!(normalised_hypervolume(&pts, REF, [10.0, 0.0]), 0.0);
    }

    #[test]
    fn front_is_sorted_non_dominated_unique() {
        let pts = [
            [5.0, 4.0],
            [2.0, 8.0],
            [6.0, 6.0],
            [5.0, 4.0],
            [9.0, 1.0],
            [2.0, 9.0],
            [f64::NAN, 0.0],
        ];
        assert_eq!(pareto_front(&pts), vec![[2.0, 8.0], [5.0, 4.0], [9.0, 1.0]]);
        assert!(pareto_front(&[]).is_empty());
    }

    /// Inclusion–exclusion over subsets: the union of the boxes `[p, ref]` has area
    /// `Σ_{S≠∅} (−1)^{|S|+1} area(∩_S)`, and the intersection of such boxes is the box from the
    /// coordinate-wise maximum of `S` to the reference.
    fn inclusion_exclusion(points: &[[f64; 2]], reference: [f64; 2]) -> f64 {
        let n = points.len();
        let mut total = 0.0;
        for mask in 1u32..(1 << n) {
            let mut corner = [f64::NEG_INFINITY; 2];
            for (i, p) in points.iter().enumerate() {
                if mask & (1 << i) != 0 {
                    corner = [corner[0].max(p[0]), corner[1].max(p[1])];
                }
            }
            let area = (reference[0] - corner[0]).max(0.0) * (reference[1] - corner[1]).max(0.0);
            let sign = if mask.count_ones() % 2 == 1 {
                1.0
            } else {
                -1.0
            };
            total += sign * area;
        }
        total
    }

    /// Counts grid cells whose centre some point dominates (cell size 1 on integer points, so
    /// the count is exact).
    fn grid_count(points: &[[f64; 2]], reference: [f64; 2]) -> f64 {
        let mut cells = 0usize;
        for i in 0..reference[0] as i64 {
            for j in 0..reference[1] as i64 {
                let c = [i as f64 + 0.5, j as f64 + 0.5];
                if points.iter().any(|p| p[0] <= c[0] && p[1] <= c[1]) {
                    cells += 1;
                }
            }
        }
        cells as f64
    }

    #[test]
    fn matches_brute_force_on_random_sets() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        for _ in 0..300 {
            let n = rng.random_range(0..=10);
            let reference = [10.0, 10.0];
            // Integer points, some outside the box, so the grid count is exact.
            let int_pts: Vec<[f64; 2]> = (0..n)
                .map(|_| {
                    [
                        rng.random_range(-2..=12) as f64,
                        rng.random_range(-2..=12) as f64,
                    ]
                })
                .collect();
            // The grid covers [0, 10]^2, so clip the lower side there for this comparison.
            let clipped: Vec<[f64; 2]> = int_pts
                .iter()
                .map(|p| [p[0].max(0.0), p[1].max(0.0)])
                .collect();
            let hv = hypervolume_2d(&clipped, reference);
            assert_eq!(hv, grid_count(&clipped, reference), "{clipped:?}");
            let nh = normalised_hypervolume(&int_pts, reference, [0.0, 0.0]);
            assert!((nh - hv).abs() < 1e-9, "{nh} vs {hv}");

            // Real-valued points against inclusion–exclusion.
            let real_pts: Vec<[f64; 2]> = (0..n)
                .map(|_| [rng.random_range(-1.0..11.0), rng.random_range(-1.0..11.0)])
                .collect();
            let hv = hypervolume_2d(&real_pts, reference);
            let ie = inclusion_exclusion(&real_pts, reference);
            assert!((hv - ie).abs() < 1e-9 * (1.0 + ie.abs()), "{hv} vs {ie}");
            // The front carries the whole hypervolume, and no front point dominates another.
            let front = pareto_front(&real_pts);
            assert!((hypervolume_2d(&front, reference) - hv).abs() < 1e-9 * (1.0 + hv));
            for w in front.windows(2) {
                assert!(w[0][0] < w[1][0] && w[0][1] > w[1][1]);
            }
            for p in &real_pts {
                assert!(front.iter().any(|f| f[0] <= p[0] && f[1] <= p[1]));
            }
        }
    }
}
