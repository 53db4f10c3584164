//! The path planner (thesis §6.2, `find_path`): a sequence of feasible wrist positions
//! from a start to a target, each about one step from the last.
//!
//! The feasible set is a cloud of wrist positions (m, thorax frame) at which the static
//! controller can hold the arm. A reach is planned as a chain of such points so that every
//! intermediate hold is feasible and consecutive holds are close enough for the follower to
//! move between them.
//!
//! # The rule
//!
//! From the current point, the candidates are the `neighbours` (k, default 200) nearest
//! feasible points whose distance lies in the step window [`min_step_fraction`·d,
//! `max_step_fraction`·d] (default [0.5 d, 1.5 d], d = `step_m`, default 0.04 m). The next
//! waypoint is the candidate with the smallest remaining distance to the target (ties: the
//! lower index), and it must be strictly closer to the target than the current point. The
//! plan ends when the current point is within `tolerance_m` of the target, or when it is
//! the goal, the feasible point nearest the target (a target outside the feasible set is
//! approached as closely as the set allows; [`Path::within_tolerance`] tells which).
//!
//! Two refinements of the thesis rule, both documented choices:
//!
//! * The k nearest are taken among the points at least the minimum step away, not among all
//!   points. With plain k-nearest, a dense feasible set (more than k points within 0.5 d)
//!   would leave no candidate in the window and fail spuriously; where the set is sparse
//!   enough for the plain rule to work, the candidates are a superset of its candidates.
//! * The goal is always a candidate when it is within the maximum step, even if closer than
//!   the minimum step: the last step may be short, never long. It is then also the best
//!   candidate, having the smallest remaining distance of any point.
//!
//! Because the remaining distance decreases strictly at every step, no point is visited
//! twice and the plan has at most as many steps as there are points: it cannot loop. When
//! no candidate makes progress (a gap in the feasible set wider than the window, or a
//! pocket the greedy rule cannot leave), the planner returns [`PathError::Unreachable`].
//!
//! # Why a small k-d tree of our own
//!
//! Each step is one k-nearest query in 3-D over a static point set of at most some 10⁵
//! points. The `kiddo` crate was considered: its current major version (6) needs Rust 1.89,
//! above this crate's `rust-version` (1.85), and the 5.x line that fits, even with default
//! features off, brings in 15 crates, among them `generator` (stackful coroutines with a
//! C/assembly build script) and proc-macro dependencies, for about 30 s of extra build on
//! the shared build machines. The static tree here (median splits on the widest axis,
//! implicit in one array, bounded max-heap for the k best) is about a hundred lines and has
//! no dependencies.

use crate::sim::kinematics::distance_m as distance;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Default step distance d (m), thesis §6.2.
pub const DEFAULT_STEP_M: f64 = 0.04;
/// Default number of nearest neighbours examined per step, thesis §6.2.
pub const DEFAULT_NEIGHBOURS: usize = 200;
/// Default reach tolerance (m): a quarter of the default step.
pub const DEFAULT_TOLERANCE_M: f64 = 0.01;
/// Default shortest step, as a fraction of d.
pub const DEFAULT_MIN_STEP_FRACTION: f64 = 0.5;
/// Default longest step, as a fraction of d.
pub const DEFAULT_MAX_STEP_FRACTION: f64 = 1.5;

/// Options of [`find_path`]. See the module documentation for how they are used.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PathOptions {
    /// The nominal step distance d (m), > 0.
    pub step_m: f64,
    /// k: how many nearest feasible points (beyond the minimum step) are examined, ≥ 1.
    pub neighbours: usize,
    /// The plan ends once a waypoint is this close to the target (m), ≥ 0.
    pub tolerance_m: f64,
    /// Shortest allowed step as a fraction of d, ≥ 0.
    pub min_step_fraction: f64,
    /// Longest allowed step as a fraction of d, > `min_step_fraction`.
    pub max_step_fraction: f64,
}

impl Default for PathOptions {
    fn default() -> Self {
        Self {
            step_m: DEFAULT_STEP_M,
            neighbours: DEFAULT_NEIGHBOURS,
            tolerance_m: DEFAULT_TOLERANCE_M,
            min_step_fraction: DEFAULT_MIN_STEP_FRACTION,
            max_step_fraction: DEFAULT_MAX_STEP_FRACTION,
        }
    }
}

impl PathOptions {
    /// The shortest allowed step (m).
    pub fn min_step_m(&self) -> f64 {
        self.min_step_fraction * self.step_m
    }

    /// The longest allowed step (m).
    pub fn max_step_m(&self) -> f64 {
        self.max_step_fraction * self.step_m
    }

    fn validate(&self) -> Result<(), PathError> {
        let bad = |field, value, reason| {
            Err(PathError::BadOption {
                field,
                value,
                reason,
            })
        };
        if !(self.step_m.is_finite() && self.step_m > 0.0) {
            return bad("step_m", self.step_m, "it must be finite and > 0");
        }
        if self.neighbours == 0 {
            return bad("neighbours", 0.0, "it must be at least 1");
        }
        if !(self.tolerance_m.is_finite() && self.tolerance_m >= 0.0) {
            return bad("tolerance_m", self.tolerance_m, "it must be finite and ≥ 0");
        }
        if !(self.min_step_fraction.is_finite() && self.min_step_fraction >= 0.0) {
            return bad(
                "min_step_fraction",
                self.min_step_fraction,
                "it must be finite and ≥ 0",
            );
        }
        if !(self.max_step_fraction.is_finite() && self.max_step_fraction > self.min_step_fraction)
        {
            return bad(
                "max_step_fraction",
                self.max_step_fraction,
                "it must be finite and > min_step_fraction",
            );
        }
        Ok(())
    }
}

/// Where a plan starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PathStart {
    /// A feasible point, by its index in the point set.
    Index(usize),
    /// A position (m); the plan starts at the nearest feasible point.
    Position([f64; 3]),
}

/// A planned path.
#[derive(Debug, Clone, PartialEq)]
pub struct Path {
    /// Indices of the waypoints in the feasible point set, start first; never repeated.
    pub indices: Vec<usize>,
    /// The waypoints' positions (m), one per index.
    pub waypoints_m: Vec<[f64; 3]>,
    /// Distance from the last waypoint to the target (m).
    pub remaining_m: f64,
    /// Whether `remaining_m` ≤ the tolerance. False when the target is farther than the
    /// tolerance from every feasible point and the path ends at the nearest one.
    pub within_tolerance: bool,
}

/// An invalid planner input, or a target the greedy rule cannot reach. Input errors name
/// their field.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum PathError {
    #[error("`points_m` is empty: there is no feasible point to plan through")]
    EmptyPointSet,
    #[error("`{field}` entry {index} is not finite")]
    NonFinite { field: &'static str, index: usize },
    #[error("`start` index {index} is out of range for {len} feasible points")]
    StartOutOfRange { index: usize, len: usize },
    #[error("the option `{field}` = {value} is invalid: {reason}")]
    BadOption {
        field: &'static str,
        value: f64,
        reason: &'static str,
    },
    #[error(
        "the target is unreachable: after {steps} steps, no feasible point within the step \
         window of point {at_index} is closer to the target ({remaining_m:.4} m away)"
    )]
    Unreachable {
        at_index: usize,
        remaining_m: f64,
        steps: usize,
    },
}

/// Plans a path through `points_m`; builds a [`FeasibleSet`] for one query. To plan several
/// paths through the same set, build the set once and call [`FeasibleSet::find_path`].
pub fn find_path(
    points_m: &[[f64; 3]],
    start: PathStart,
    target_m: [f64; 3],
    options: &PathOptions,
) -> Result<Path, PathError> {
    FeasibleSet::new(points_m)?.find_path(start, target_m, options)
}

/// A feasible point set indexed for nearest-neighbour queries.
#[derive(Debug, Clone)]
pub struct FeasibleSet {
    points_m: Vec<[f64; 3]>,
    tree: KdTree,
}

impl FeasibleSet {
    /// Indexes a non-empty set of finite wrist positions (m). Duplicates are allowed.
    pub fn new(points_m: &[[f64; 3]]) -> Result<Self, PathError> {
        if points_m.is_empty() {
            return Err(PathError::EmptyPointSet);
        }
        if let Some(index) = points_m
            .iter()
            .position(|p| !p.iter().all(|x| x.is_finite()))
        {
            return Err(PathError::NonFinite {
                field: "points_m",
                index,
            });
        }
        Ok(Self {
            points_m: points_m.to_vec(),
            tree: KdTree::build(points_m),
        })
    }

    /// The feasible points (m), in their original order.
    pub fn points_m(&self) -> &[[f64; 3]] {
        &self.points_m
    }

    pub fn len(&self) -> usize {
        self.points_m.len()
    }

    /// Always false: a set is never built empty.
    pub fn is_empty(&self) -> bool {
        self.points_m.is_empty()
    }

    /// The feasible point nearest `position_m` (ties: the lower index) and its distance (m).
    pub fn nearest(&self, position_m: [f64; 3]) -> Result<(usize, f64), PathError> {
        check_position("position_m", &position_m)?;
        Ok(self.nearest_unchecked(&position_m))
    }

    fn nearest_unchecked(&self, position_m: &[f64; 3]) -> (usize, f64) {
        let mut heap = BinaryHeap::with_capacity(1);
        self.tree
            .k_nearest(position_m, 1, 0.0, f64::INFINITY, &mut heap);
        // The set is non-empty and the shell unbounded, so there is always a nearest point;
        // the fallback is unreachable.
        heap.peek()
            .map_or((0, f64::INFINITY), |n| (n.id, n.dist2.sqrt()))
    }

    /// Plans a path from `start` toward `target_m` (m) by the rule of the module
    /// documentation.
    pub fn find_path(
        &self,
        start: PathStart,
        target_m: [f64; 3],
        options: &PathOptions,
    ) -> Result<Path, PathError> {
        options.validate()?;
        check_position("target_m", &target_m)?;
        let start_index = match start {
            PathStart::Index(index) if index < self.len() => index,
            PathStart::Index(index) => {
                return Err(PathError::StartOutOfRange {
                    index,
                    len: self.len(),
                });
            }
            PathStart::Position(p) => {
                check_position("start", &p)?;
                self.nearest_unchecked(&p).0
            }
        };
        let (goal, goal_remaining_m) = self.nearest_unchecked(&target_m);
        let (min_step_m, max_step_m) = (options.min_step_m(), options.max_step_m());
        let k = options.neighbours.min(self.len());
        let mut heap = BinaryHeap::with_capacity(k);

        let mut current = start_index;
        let mut remaining_m = distance(&self.points_m[current], &target_m);
        let mut indices = vec![current];
        loop {
            let within_tolerance = remaining_m <= options.tolerance_m;
            // `<=` rather than `current == goal`: a point tied with the goal is as close to
            // the target as the feasible set allows.
            if within_tolerance || remaining_m <= goal_remaining_m {
                return Ok(Path {
                    waypoints_m: indices.iter().map(|&i| self.points_m[i]).collect(),
                    indices,
                    remaining_m,
                    within_tolerance,
                });
            }
            let here = self.points_m[current];
            let next = if distance(&here, &self.points_m[goal]) <= max_step_m {
                Some((goal, goal_remaining_m))
            } else {
                heap.clear();
                self.tree.k_nearest(
                    &here,
                    k,
                    min_step_m * min_step_m,
                    max_step_m * max_step_m,
                    &mut heap,
                );
                heap.iter()
                    .map(|n| (n.id, distance(&self.points_m[n.id], &target_m)))
                    .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)))
            };
            match next {
                Some((index, next_remaining_m)) if next_remaining_m < remaining_m => {
                    current = index;
                    remaining_m = next_remaining_m;
                    indices.push(index);
                }
                _ => {
                    return Err(PathError::Unreachable {
                        at_index: current,
                        remaining_m,
                        steps: indices.len() - 1,
                    });
                }
            }
        }
    }
}

fn check_position(field: &'static str, p: &[f64; 3]) -> Result<(), PathError> {
    match p.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(PathError::NonFinite { field, index }),
        None => Ok(()),
    }
}

fn distance2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// A neighbour found by a query, ordered by (squared distance, index) so that the heap's
/// top is the worst of the k best and ties resolve deterministically.
#[derive(Debug, Clone, Copy)]
struct Neighbour {
    dist2: f64,
    id: usize,
}

impl PartialEq for Neighbour {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}

impl Eq for Neighbour {}

impl PartialOrd for Neighbour {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Neighbour {
    fn cmp(&self, other: &Self) -> Ordering {
        self.dist2
            .total_cmp(&other.dist2)
            .then(self.id.cmp(&other.id))
    }
}

/// Leaves hold at most this many points; below it a linear scan beats further splits.
const LEAF_SIZE: usize = 8;

/// A static 3-D k-d tree, implicit in one array: the range [lo, hi) of `points` is a node;
/// if longer than [`LEAF_SIZE`] its median, at mid = lo + (hi − lo)/2, splits it on axis
/// `axes[mid]` into [lo, mid) (coordinates ≤ the median's) and [mid + 1, hi) (≥).
#[derive(Debug, Clone)]
struct KdTree {
    /// The points, reordered.
    points: Vec<[f64; 3]>,
    /// The original index of each reordered point.
    ids: Vec<usize>,
    /// The split axis of each node, stored at its median's position.
    axes: Vec<u8>,
}

impl KdTree {
    fn build(points: &[[f64; 3]]) -> Self {
        let mut items: Vec<([f64; 3], usize)> = points.iter().copied().zip(0..).collect();
        let mut axes = vec![0u8; items.len()];
        split(&mut items, &mut axes);
        Self {
            points: items.iter().map(|(p, _)| *p).collect(),
            ids: items.iter().map(|(_, i)| *i).collect(),
            axes,
        }
    }

    /// Collects into `heap` the k points nearest `query` among those whose squared distance
    /// lies in [min_dist2, max_dist2]. The heap's top is the farthest of them.
    fn k_nearest(
        &self,
        query: &[f64; 3],
        k: usize,
        min_dist2: f64,
        max_dist2: f64,
        heap: &mut BinaryHeap<Neighbour>,
    ) {
        if k > 0 {
            let shell = Shell {
                query,
                k,
                min_dist2,
                max_dist2,
            };
            self.search(0, self.points.len(), &shell, heap);
        }
    }

    fn search(&self, lo: usize, hi: usize, shell: &Shell, heap: &mut BinaryHeap<Neighbour>) {
        if hi - lo <= LEAF_SIZE {
            for i in lo..hi {
                self.offer(i, shell, heap);
            }
            return;
        }
        let mid = lo + (hi - lo) / 2;
        self.offer(mid, shell, heap);
        let axis = usize::from(self.axes[mid]);
        let diff = shell.query[axis] - self.points[mid][axis];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(near.0, near.1, shell, heap);
        // Every point beyond the split plane is at least |diff| away.
        let bound2 = match heap.peek() {
            Some(worst) if heap.len() == shell.k => worst.dist2,
            _ => shell.max_dist2,
        };
        if diff * diff <= bound2 {
            self.search(far.0, far.1, shell, heap);
        }
    }

    fn offer(&self, i: usize, shell: &Shell, heap: &mut BinaryHeap<Neighbour>) {
        let dist2 = distance2(&self.points[i], shell.query);
        if dist2 < shell.min_dist2 || dist2 > shell.max_dist2 {
            return;
        }
        let candidate = Neighbour {
            dist2,
            id: self.ids[i],
        };
        if heap.len() < shell.k {
            heap.push(candidate);
        } else if heap.peek().is_some_and(|worst| candidate < *worst) {
            heap.pop();
            heap.push(candidate);
        }
    }
}

/// One query: its point, k and the admissible squared distances.
struct Shell<'a> {
    query: &'a [f64; 3],
    k: usize,
    min_dist2: f64,
    max_dist2: f64,
}

/// Orders `items` into the implicit tree (see [`KdTree`]), splitting on the axis of widest
/// spread. Ties on the coordinate are broken by index, so the tree is deterministic.
fn split(items: &mut [([f64; 3], usize)], axes: &mut [u8]) {
    let len = items.len();
    if len <= LEAF_SIZE {
        return;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for (p, _) in items.iter() {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let mut axis = 0;
    for a in 1..3 {
        if hi[a] - lo[a] > hi[axis] - lo[axis] {
            axis = a;
        }
    }
    let mid = len / 2;
    items.select_nth_unstable_by(mid, |x, y| {
        x.0[axis].total_cmp(&y.0[axis]).then(x.1.cmp(&y.1))
    });
    // axis < 3, so the narrowing is exact.
    axes[mid] = axis as u8;
    let (left, right) = items.split_at_mut(mid);
    let (left_axes, right_axes) = axes.split_at_mut(mid);
    split(left, left_axes);
    split(&mut right[1..], &mut right_axes[1..]);
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    use crate::rng::SplitMix64 as Rng;

    fn point(rng: &mut Rng, lo: f64, hi: f64) -> [f64; 3] {
        [
            rng.uniform(lo, hi),
            rng.uniform(lo, hi),
            rng.uniform(lo, hi),
        ]
    }

    /// A cubic grid of n³ points with the given spacing (m), starting at `origin`.
    fn grid(n: usize, spacing_m: f64, origin: [f64; 3]) -> Vec<[f64; 3]> {
        let mut points = Vec::with_capacity(n * n * n);
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    points.push([
                        origin[0] + i as f64 * spacing_m,
                        origin[1] + j as f64 * spacing_m,
                        origin[2] + k as f64 * spacing_m,
                    ]);
                }
            }
        }
        points
    }

    /// Checks every invariant of a successful plan.
    fn assert_valid_path(points: &[[f64; 3]], target: [f64; 3], opts: &PathOptions, p: &Path) {
        assert!(!p.indices.is_empty());
        assert_eq!(p.indices.len(), p.waypoints_m.len());
        let unique: HashSet<usize> = p.indices.iter().copied().collect();
        assert_eq!(unique.len(), p.indices.len(), "a point was revisited");
        for (&i, w) in p.indices.iter().zip(&p.waypoints_m) {
            assert_eq!(points[i], *w);
        }
        let goal_dist = points
            .iter()
            .map(|q| distance(q, &target))
            .fold(f64::INFINITY, f64::min);
        let last = p.waypoints_m.len() - 1;
        for (s, pair) in p.waypoints_m.windows(2).enumerate() {
            let step = distance(&pair[0], &pair[1]);
            assert!(
                step <= opts.max_step_m() + 1e-12,
                "step {s}: {step} m too long"
            );
            // Only a final step onto the goal (nearest point to the target) may be short.
            let onto_goal = s + 1 == last && distance(&pair[1], &target) <= goal_dist;
            assert!(
                step >= opts.min_step_m() - 1e-12 || onto_goal,
                "step {s}: {step} m too short"
            );
            assert!(distance(&pair[1], &target) < distance(&pair[0], &target));
        }
        let remaining = distance(&p.waypoints_m[last], &target);
        assert_eq!(remaining, p.remaining_m);
        assert_eq!(p.within_tolerance, remaining <= opts.tolerance_m);
        if !p.within_tolerance {
            assert!(remaining <= goal_dist, "stopped short of the goal");
        }
    }

    #[test]
    fn reaches_the_target_across_a_grid() {
        let points = grid(16, 0.01, [0.0; 3]);
        let opts = PathOptions::default();
        let target = [0.152, 0.148, 0.149];
        let p = find_path(&points, PathStart::Index(0), target, &opts).expect("reachable");
        assert_valid_path(&points, target, &opts, &p);
        assert!(p.within_tolerance);
        assert!(distance(&p.waypoints_m[p.indices.len() - 1], &target) <= opts.tolerance_m);
        // 0.26 m at up to 0.06 m a step.
        assert!(p.indices.len() >= 6, "{} waypoints", p.indices.len());
    }

    #[test]
    fn reaches_targets_from_many_starts_on_a_coarse_grid() {
        // A 2 cm grid: the window [2, 6] cm holds few points, and the tolerance is tight.
        let points = grid(11, 0.02, [-0.1, 0.2, 0.0]);
        let set = FeasibleSet::new(&points).expect("valid");
        let opts = PathOptions {
            tolerance_m: 0.005,
            ..PathOptions::default()
        };
        let mut rng = Rng(11);
        for _ in 0..100 {
            let start = PathStart::Position(point(&mut rng, -0.12, 0.12));
            let target = points[(rng.next_u64() % points.len() as u64) as usize];
            let p = set
                .find_path(start, target, &opts)
                .expect("grid is connected");
            assert_valid_path(&points, target, &opts, &p);
            assert!(p.within_tolerance);
        }
    }

    #[test]
    fn dense_point_sets_still_find_steps() {
        // At 5 mm spacing, ~270 points lie within 0.5 d = 2 cm: plain k-nearest with k = 200
        // would see none of the window.
        let points = grid(21, 0.005, [0.0; 3]);
        let opts = PathOptions::default();
        let start = PathStart::Position([0.05, 0.05, 0.05]);
        let close = points
            .iter()
            .filter(|q| distance(q, &[0.05; 3]) < opts.min_step_m())
            .count();
        assert!(close > opts.neighbours, "only {close} points inside 0.5 d");
        let target = [0.0, 0.1, 0.1];
        let p = find_path(&points, start, target, &opts).expect("reachable");
        assert_valid_path(&points, target, &opts, &p);
        assert!(p.within_tolerance);
    }

    #[test]
    fn start_position_snaps_to_the_nearest_point() {
        let points = grid(8, 0.02, [0.0; 3]);
        let start = [0.021, 0.039, -0.003];
        let target = [0.14, 0.14, 0.14];
        let opts = PathOptions::default();
        let p = find_path(&points, PathStart::Position(start), target, &opts).expect("ok");
        assert_eq!(p.waypoints_m[0], [0.02, 0.04, 0.0]);
        assert_valid_path(&points, target, &opts, &p);
    }

    #[test]
    fn start_within_tolerance_is_a_single_waypoint() {
        let points = grid(5, 0.02, [0.0; 3]);
        let p = find_path(
            &points,
            PathStart::Index(7),
            points[7],
            &PathOptions::default(),
        )
        .expect("ok");
        assert_eq!(p.indices, vec![7]);
        assert!(p.within_tolerance);
        assert_eq!(p.remaining_m, 0.0);
    }

    #[test]
    fn target_outside_the_set_ends_at_the_nearest_feasible_point() {
        let points = grid(6, 0.02, [0.0; 3]);
        let target = [0.5, 0.05, 0.05];
        let opts = PathOptions::default();
        let p = find_path(&points, PathStart::Index(0), target, &opts).expect("ok");
        assert_valid_path(&points, target, &opts, &p);
        assert!(!p.within_tolerance);
        let (goal, goal_m) = FeasibleSet::new(&points)
            .expect("valid")
            .nearest(target)
            .expect("finite");
        assert_eq!(p.remaining_m, goal_m);
        assert_eq!(p.indices.last(), Some(&goal));
    }

    #[test]
    fn a_gap_wider_than_the_window_is_unreachable() {
        // Two slabs 0.1 m apart; the longest step is 1.5 × 0.04 = 0.06 m.
        let mut points = grid(5, 0.02, [0.0; 3]);
        points.extend(grid(5, 0.02, [0.18, 0.0, 0.0]));
        let opts = PathOptions::default();
        let err = find_path(&points, PathStart::Index(0), [0.26, 0.04, 0.04], &opts)
            .expect_err("the gap cannot be crossed");
        match err {
            PathError::Unreachable {
                at_index,
                remaining_m,
                steps,
            } => {
                // Stuck at the near slab's face x = 0.08 m.
                assert_eq!(points[at_index][0], 0.08);
                assert!(remaining_m > 0.1);
                assert!(steps >= 1);
            }
            other => panic!("unexpected {other:?}"),
        }

        // A wider window bridges the gap.
        let wide = PathOptions {
            max_step_fraction: 3.0,
            ..opts
        };
        let p = find_path(&points, PathStart::Index(0), [0.26, 0.04, 0.04], &wide).expect("ok");
        assert!(p.within_tolerance);
    }

    #[test]
    fn random_clouds_either_plan_validly_or_report_unreachable() {
        let mut rng = Rng(12);
        let mut planned = 0;
        let mut unreachable = 0;
        for trial in 0..40 {
            let n = 200 + (rng.next_u64() % 1800) as usize;
            let points: Vec<[f64; 3]> = (0..n).map(|_| point(&mut rng, -0.15, 0.15)).collect();
            let set = FeasibleSet::new(&points).expect("valid");
            let opts = PathOptions {
                neighbours: [1, 5, 200][trial % 3],
                ..PathOptions::default()
            };
            for _ in 0..10 {
                let target = point(&mut rng, -0.2, 0.2);
                let start = PathStart::Index((rng.next_u64() % n as u64) as usize);
                match set.find_path(start, target, &opts) {
                    Ok(p) => {
                        assert_valid_path(&points, target, &opts, &p);
                        planned += 1;
                    }
                    Err(PathError::Unreachable { steps, .. }) => {
                        assert!(steps < n);
                        unreachable += 1;
                    }
                    Err(other) => panic!("unexpected {other:?}"),
                }
            }
        }
        // Both outcomes must occur for the test to exercise both.
        assert!(
            planned > 100 && unreachable > 20,
            "{planned} / {unreachable}"
        );
    }

    #[test]
    fn kd_tree_matches_brute_force() {
        let mut rng = Rng(13);
        for n in [1, 5, 8, 9, 17, 300] {
            let mut points: Vec<[f64; 3]> = (0..n).map(|_| point(&mut rng, 0.0, 1.0)).collect();
            if n > 10 {
                // Duplicates and a flat layer exercise ties.
                points[3] = points[4];
                for p in points.iter_mut().take(n / 3) {
                    p[2] = 0.5;
                }
            }
            let tree = KdTree::build(&points);
            for _ in 0..50 {
                let q = point(&mut rng, -0.2, 1.2);
                let k = 1 + (rng.next_u64() % 20) as usize;
                let lo = rng.uniform(0.0, 0.3);
                let (min2, max2) = (lo * lo, (lo + 0.4) * (lo + 0.4));
                let mut heap = BinaryHeap::new();
                tree.k_nearest(&q, k, min2, max2, &mut heap);
                let found: Vec<usize> = heap.into_sorted_vec().iter().map(|n| n.id).collect();
                let mut expected: Vec<Neighbour> = points
                    .iter()
                    .enumerate()
                    .map(|(id, p)| Neighbour {
                        dist2: distance2(p, &q),
                        id,
                    })
                    .filter(|n| n.dist2 >= min2 && n.dist2 <= max2)
                    .collect();
                expected.sort();
                let expected: Vec<usize> = expected.iter().take(k).map(|n| n.id).collect();
                assert_eq!(found, expected);
            }
        }
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        let points = grid(3, 0.02, [0.0; 3]);
        let opts = PathOptions::default();
        let target = [0.04; 3];
        let plan = |points: &[[f64; 3]], start, target, opts: &PathOptions| {
            find_path(points, start, target, opts).expect_err("must be rejected")
        };

        assert_eq!(
            plan(&[], PathStart::Index(0), target, &opts),
            PathError::EmptyPointSet
        );
        let mut bad = points.clone();
        bad[5][1] = f64::NAN;
        assert_eq!(
            plan(&bad, PathStart::Index(0), target, &opts),
            PathError::NonFinite {
                field: "points_m",
                index: 5
            }
        );
        assert_eq!(
            plan(&points, PathStart::Index(27), target, &opts),
            PathError::StartOutOfRange { index: 27, len: 27 }
        );
        assert_eq!(
            plan(
                &points,
                PathStart::Position([0.0, f64::INFINITY, 0.0]),
                target,
                &opts
            ),
            PathError::NonFinite {
                field: "start",
                index: 1
            }
        );
        assert_eq!(
            plan(&points, PathStart::Index(0), [0.0, 0.0, f64::NAN], &opts),
            PathError::NonFinite {
                field: "target_m",
                index: 2
            }
        );
        let bad_options = [
            (
                "step_m",
                PathOptions {
                    step_m: 0.0,
                    ..opts
                },
            ),
            (
                "step_m",
                PathOptions {
                    step_m: f64::NAN,
                    ..opts
                },
            ),
            (
                "neighbours",
                PathOptions {
                    neighbours: 0,
                    ..opts
                },
            ),
            (
                "tolerance_m",
                PathOptions {
                    tolerance_m: -0.01,
                    ..opts
                },
            ),
            (
                "min_step_fraction",
                PathOptions {
                    min_step_fraction: -0.5,
                    ..opts
                },
            ),
            (
                "max_step_fraction",
                PathOptions {
                    max_step_fraction: 0.5,
                    ..opts
                },
            ),
            (
                "max_step_fraction",
                PathOptions {
                    max_step_fraction: f64::INFINITY,
                    ..opts
                },
            ),
        ];
        for (name, bad) in bad_options {
            match plan(&points, PathStart::Index(0), target, &bad) {
                PathError::BadOption { field, .. } => assert_eq!(field, name),
                other => panic!("unexpected {other:?}"),
            }
        }
        // A huge k is clamped to the set's size rather than allocated.
        let huge = PathOptions {
            neighbours: usize::MAX,
            ..opts
        };
        assert!(find_path(&points, PathStart::Index(0), target, &huge).is_ok());
        assert!(
            FeasibleSet::new(&points)
                .expect("valid")
                .nearest([f64::NAN; 3])
                .is_err()
        );
    }
}
