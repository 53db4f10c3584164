//! Wrist targets for identification (thesis §5.1, Table 5.1): a linearly spaced grid, and a
//! held-out set offset from it for validation.

use serde::{Deserialize, Serialize};

/// The thesis's shoulder: the glenohumeral centre of the arm the Table 5.1 grid was laid
/// out for (DAS3 at its passive equilibrium), rounded to 1 cm. Grids for other models are
/// shifted by their own GH centre minus this point, so that every target keeps its
/// offset from the shoulder.
pub const THESIS_SHOULDER_M: [f64; 3] = [0.17, -0.03, 0.07];

/// A linearly spaced grid of wrist targets, thorax frame (m).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// Start and end of each axis (Table 5.1: x 0.3 → −0.08, y 0 → −0.3, z −0.1 → −0.35).
    pub x_m: [f64; 2],
    pub y_m: [f64; 2],
    pub z_m: [f64; 2],
    /// Points per axis (4 × 4 × 4 = 64 in the thesis).
    pub counts: [usize; 3],
}

impl Default for GridSpec {
    fn default() -> Self {
        GridSpec {
            x_m: [0.3, -0.08],
            y_m: [0.0, -0.3],
            z_m: [-0.1, -0.35],
            counts: [4, 4, 4],
        }
    }
}

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum TargetError {
    #[error("grid `{field}` is invalid: {reason}")]
    Invalid { field: &'static str, reason: String },
}

fn linspace(a: f64, b: f64, n: usize) -> Vec<f64> {
    if n == 1 {
        return vec![0.5 * (a + b)];
    }
    (0..n)
        .map(|i| {
            if i + 1 == n {
                b
            } else {
                a + (b - a) * i as f64 / (n - 1) as f64
            }
        })
        .collect()
}

impl GridSpec {
    /// A grid with about `total` points: the thesis's proportions, `round(total^(1/3))`
    /// per axis (64 → 4×4×4, 27 → 3×3×3).
    pub fn with_total(total: usize) -> GridSpec {
        let k = (total as f64).cbrt().round().max(1.0) as usize;
        GridSpec {
            counts: [k, k, k],
            ..GridSpec::default()
        }
    }

    pub fn validate(&self) -> Result<(), TargetError> {
        for (field, r) in [("x_m", self.x_m), ("y_m", self.y_m), ("z_m", self.z_m)] {
            if !(r[0].is_finite() && r[1].is_finite()) || r[0] == r[1] {
                return Err(TargetError::Invalid {
                    field,
                    reason: "needs two finite, distinct values".into(),
                });
            }
        }
        let total = self
            .counts
            .iter()
            .try_fold(1usize, |acc, &c| acc.checked_mul(c));
        if self.counts.contains(&0) || total.is_none_or(|t| t > 100_000) {
            return Err(TargetError::Invalid {
                field: "counts",
                reason: format!("{:?}: each ≥ 1 and at most 100000 points", self.counts),
            });
        }
        Ok(())
    }

    /// The grid points, x fastest, shifted by `offset_m`.
    pub fn points(&self, offset_m: [f64; 3]) -> Result<Vec<[f64; 3]>, TargetError> {
        self.validate()?;
        let xs = linspace(self.x_m[0], self.x_m[1], self.counts[0]);
        let ys = linspace(self.y_m[0], self.y_m[1], self.counts[1]);
        let zs = linspace(self.z_m[0], self.z_m[1], self.counts[2]);
        let mut out = Vec::with_capacity(xs.len() * ys.len() * zs.len());
        for z in &zs {
            for y in &ys {
                for x in &xs {
                    out.push([x + offset_m[0], y + offset_m[1], z + offset_m[2]]);
                }
            }
        }
        Ok(out)
    }

    /// Held-out targets: a `k×k×k` grid over the same box, inset by half a training cell
    /// (at most a quarter of the range) on each side, so that no held-out point coincides
    /// with a training point (27 by default).
    pub fn held_out(
        &self,
        per_axis: usize,
        offset_m: [f64; 3],
    ) -> Result<Vec<[f64; 3]>, TargetError> {
        self.validate()?;
        let inset = |r: [f64; 2], n: usize| {
            let range = r[1] - r[0];
            let d = (0.5 * range / (n.max(2) - 1) as f64)
                .abs()
                .min(0.25 * range.abs())
                * range.signum();
            [r[0] + d, r[1] - d]
        };
        let spec = GridSpec {
            x_m: inset(self.x_m, self.counts[0]),
            y_m: inset(self.y_m, self.counts[1]),
            z_m: inset(self.z_m, self.counts[2]),
            counts: [per_axis; 3],
        };
        spec.points(offset_m)
    }
}

/// `n` of `points`, spread out: farthest-point sampling from the point nearest the
/// centroid (Gonzalez 1985), so a reduced protocol covers the same workspace as the
/// full grid with a quarter of the targets. Keeps the original order; all when n ≥ len.
pub fn spread_subset(points: &[[f64; 3]], n: usize) -> Vec<[f64; 3]> {
    if n >= points.len() {
        return points.to_vec();
    }
    let d2 = |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>();
    let count = points.len() as f64;
    let centroid = [0, 1, 2].map(|k| points.iter().map(|p| p[k]).sum::<f64>() / count);
    let mut chosen = vec![false; points.len()];
    let mut nearest = vec![f64::INFINITY; points.len()];
    let mut next = (0..points.len())
        .min_by(|&a, &b| d2(&points[a], &centroid).total_cmp(&d2(&points[b], &centroid)));
    for _ in 0..n {
        let Some(i) = next else { break };
        chosen[i] = true;
        for (j, p) in points.iter().enumerate() {
            nearest[j] = nearest[j].min(d2(p, &points[i]));
        }
        next = (0..points.len())
            .filter(|&j| !chosen[j])
            .max_by(|&a, &b| nearest[a].total_cmp(&nearest[b]).then(b.cmp(&a)));
    }
    points
        .iter()
        .zip(&chosen)
        .filter(|(_, c)| **c)
        .map(|(p, _)| *p)
        .collect()
}

/// Offset that carries the thesis grid to a model whose GH centre is `shoulder_m`.
pub fn shoulder_offset(shoulder_m: [f64; 3]) -> [f64; 3] {
    [
        shoulder_m[0] - THESIS_SHOULDER_M[0],
        shoulder_m[1] - THESIS_SHOULDER_M[1],
        shoulder_m[2] - THESIS_SHOULDER_M[2],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thesis_grid_has_64_points_on_table_5_1_corners() {
        let p = GridSpec::default().points([0.0; 3]).unwrap();
        assert_eq!(p.len(), 64);
        assert_eq!(p[0], [0.3, 0.0, -0.1]);
        assert_eq!(p[63], [-0.08, -0.3, -0.35]);
    }

    #[test]
    fn held_out_points_avoid_training_points() {
        let g = GridSpec::default();
        let train = g.points([0.0; 3]).unwrap();
        let test = g.held_out(3, [0.0; 3]).unwrap();
        assert_eq!(test.len(), 27);
        for t in &test {
            for p in &train {
                let d: f64 = (0..3).map(|i| (t[i] - p[i]).powi(2)).sum::<f64>().sqrt();
                assert!(d > 0.02, "{t:?} too close to {p:?}");
            }
        }
    }

    #[test]
    fn spread_subset_covers_the_grid() {
        let grid = GridSpec::default().points([0.0; 3]).unwrap();
        let sub = spread_subset(&grid, 16);
        assert_eq!(sub.len(), 16);
        let span = |pts: &[[f64; 3]], k: usize| {
            let v = pts.iter().map(|p| p[k]);
            v.clone().fold(f64::NEG_INFINITY, f64::max) - v.fold(f64::INFINITY, f64::min)
        };
        for k in 0..3 {
            assert!((span(&sub, k) - span(&grid, k)).abs() < 1e-12, "axis {k}");
        }
        let mut dedup = sub.clone();
        dedup.dedup();
        assert_eq!(dedup.len(), 16);
        assert_eq!(spread_subset(&grid, 100).len(), 64);
    }

    #[test]
    fn bad_grids_are_rejected() {
        let g = GridSpec {
            counts: [4, 0, 4],
            ..GridSpec::default()
        };
        assert!(g.points([0.0; 3]).is_err());
        let g = GridSpec {
            x_m: [f64::NAN, 0.1],
            ..GridSpec::default()
        };
        assert!(g.points([0.0; 3]).is_err());
    }
}
