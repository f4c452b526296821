//! Coarsening: make room under the [`MapBudget`](super::MapBudget) by merging, then dropping, the
//! least useful Gaussians, so that an insertion or a densification never takes the map past it.
//!
//! # Usefulness
//! `u_i = opacity_i * (1 + observations_i) / (1 + d_i / distance_scale)`, where `d_i` is the
//! distance from the Gaussian's mean to the nearest window camera centre: faint Gaussians that few
//! keyframes see, far from where the camera is now, go first (the issue's "low opacity x few
//! observations, far from the window"). The `+1` keeps the observation count from zeroing every
//! freshly inserted Gaussian's usefulness. Ties are broken by index, so results are deterministic.
//!
//! # Merging (moment matching)
//! Only the least useful `pool_factor x R` Gaussians (for `R` removals) take part. They are
//! grouped by world-aligned cubes whose side starts at twice their median largest standard
//! deviation and doubles per round (the same nesting as [`super::voxel`]); each cube with two or
//! more members becomes one Gaussian, least useful groups first, until `R` are gone. A group
//! `G` is replaced by the Gaussian matching the first two moments of the mixture
//! `sum_i w_i N(mu_i, Sigma_i)` with `w_i = alpha_i A_i`, `A_i = s_(1) s_(2)` the product of the two
//! largest standard deviations (its footprint's area, up to pi), normalised over `G`:
//! - `mu = sum w_i mu_i`, `Sigma = sum w_i (Sigma_i + (mu_i - mu)(mu_i - mu)^T)`;
//! - scale and rotation from the eigen-decomposition of `Sigma` (a right-handed basis);
//! - colour `sum w_i c_i`;
//! - opacity `1 - prod (1 - alpha_i)^(A_i / A)`, `A` the merged footprint's area: Gaussians that
//!   tile the merged footprint keep their opacity, coincident ones compose as alpha blending
//!   does (`1 - (1 - alpha)^2` for two copies); clamped to `[1e-3, 0.99]`.
//!
//! The survivor of a group keeps the most useful member's slot, creator keyframe and the largest
//! observation count. If merging cannot free enough, the least useful remaining Gaussians are
//! dropped. The report carries the keep-mask (for `optim::GaussianAdam::retain`) and the slots
//! whose parameters were replaced (their optimiser moments are stale: reset them).

use nalgebra::{Matrix3, Vector3};

use super::budget::BudgetGate;
use super::map::{Gaussian, GaussianMap, MAX_ABS_LOG_SCALE};
use crate::error::{Error, Result};
use crate::geometry::So3;

/// What usefulness is measured against.
#[derive(Debug, Clone, Copy)]
pub struct CoarsenInputs<'a> {
    /// World camera centres of the window keyframes (empty: distance plays no part).
    pub window_centres_w: &'a [[f64; 3]],
    /// Distance at which the distance factor halves, map units (e.g. `SceneScale::scene_extent`).
    pub distance_scale: f32,
}

/// How coarsening proceeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarsenConfig {
    /// Merge before dropping (false: drop only).
    pub merge: bool,
    /// The merge pool holds the `pool_factor x removals` least useful Gaussians (>= 2).
    pub pool_factor: usize,
    /// Doubling rounds of the merge cube (each round merges coarser).
    pub merge_rounds: u8,
}

impl Default for CoarsenConfig {
    /// Merge from a pool of 4x the removals over 6 rounds (cubes up to 64x the starting side).
    fn default() -> Self {
        Self {
            merge: true,
            pool_factor: 4,
            merge_rounds: 6,
        }
    }
}

/// What a coarsening did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CoarsenReport {
    /// Gaussians removed in total (`merged_away + dropped`).
    pub removed: usize,
    /// Groups merged into one Gaussian.
    pub merged_groups: usize,
    /// Gaussians removed by merging.
    pub merged_away: usize,
    /// Gaussians removed by dropping.
    pub dropped: usize,
    /// Keep-mask over the map as it was before (apply to the optimiser state).
    pub keep: Vec<bool>,
    /// Indices, in the map as it is after, whose parameters were replaced by a merge.
    pub changed: Vec<usize>,
}

/// Usefulness of every Gaussian (module docs).
///
/// # Errors
/// [`Error::SizeMismatch`] for a map whose arrays are out of sync; [`Error::InvalidInput`] for a
/// non-finite or non-positive `distance_scale`.
pub fn usefulness(map: &GaussianMap, inputs: &CoarsenInputs<'_>) -> Result<Vec<f32>> {
    map.check_lengths()?;
    if !(inputs.distance_scale.is_finite() && inputs.distance_scale > 0.0) {
        return Err(Error::invalid(
            "coarsen distance_scale",
            format!("must be finite and > 0, got {}", inputs.distance_scale),
        ));
    }
    let inv_scale = 1.0 / f64::from(inputs.distance_scale);
    Ok((0..map.len())
        .map(|i| {
            let alpha = sigmoid(map.opacity_logits[i]);
            let obs = 1.0 + f64::from(map.observation_count[i]);
            let m = map.means[i].map(f64::from);
            let d = inputs
                .window_centres_w
                .iter()
                .map(|c| {
                    ((m[0] - c[0]).powi(2) + (m[1] - c[1]).powi(2) + (m[2] - c[2]).powi(2)).sqrt()
                })
                .fold(f64::INFINITY, f64::min);
            let d = if d.is_finite() { d } else { 0.0 };
            let u = f64::from(alpha) * obs / (1.0 + d * inv_scale);
            // A NaN parameter makes a Gaussian the least useful of all.
            if u.is_nan() { 0.0 } else { u as f32 }
        })
        .collect())
}

/// Removes Gaussians until `incoming` more fit under `gate` (nothing when they fit already).
///
/// # Errors
/// [`Error::BudgetExceeded`] when `incoming` alone exceeds the gate's limit (nothing is
/// removed); otherwise as [`coarsen`].
pub fn coarsen_to_fit(
    map: &mut GaussianMap,
    gate: &BudgetGate,
    incoming: usize,
    inputs: &CoarsenInputs<'_>,
    config: &CoarsenConfig,
) -> Result<CoarsenReport> {
    if incoming > gate.max_gaussians() {
        return Err(Error::BudgetExceeded {
            what: "gaussians (one insertion alone)".into(),
            requested: incoming as u64,
            limit: gate.max_gaussians() as u64,
        });
    }
    let excess = gate.excess(map, incoming);
    if excess == 0 {
        map.check_lengths()?;
        return Ok(CoarsenReport {
            keep: vec![true; map.len()],
            ..CoarsenReport::default()
        });
    }
    coarsen(map, excess, inputs, config)
}

/// Removes exactly `removals` Gaussians (all of them if there are fewer) by merging and dropping
/// the least useful (module docs).
///
/// # Errors
/// As [`usefulness`], and [`Error::InvalidInput`] for a `pool_factor` below 2; the map is
/// unchanged on error.
pub fn coarsen(
    map: &mut GaussianMap,
    removals: usize,
    inputs: &CoarsenInputs<'_>,
    config: &CoarsenConfig,
) -> Result<CoarsenReport> {
    if config.pool_factor < 2 {
        return Err(Error::invalid(
            "coarsen pool_factor",
            format!("must be >= 2, got {}", config.pool_factor),
        ));
    }
    let u = usefulness(map, inputs)?;
    let n = map.len();
    let removals = removals.min(n);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| u[a].total_cmp(&u[b]).then(a.cmp(&b)));

    let mut keep = vec![true; n];
    let mut replaced: Vec<(usize, Gaussian, u32, u32)> = Vec::new();
    let mut report = CoarsenReport::default();
    if config.merge && removals > 0 {
        let pool_len = removals.saturating_mul(config.pool_factor).min(n);
        merge_pool(
            map,
            &order[..pool_len],
            &u,
            removals,
            config.merge_rounds,
            &mut keep,
            &mut replaced,
            &mut report,
        );
    }
    let mut need = removals - report.merged_away;
    for &i in &order {
        if need == 0 {
            break;
        }
        if keep[i] {
            keep[i] = false;
            need -= 1;
            report.dropped += 1;
        }
    }
    // Merged parameters go into the survivors' slots before compaction.
    for (slot, g, kf, obs) in &replaced {
        if keep[*slot] {
            map.means[*slot] = g.mean;
            map.rotations[*slot] = g.rotation_wxyz;
            map.log_scales[*slot] = g.log_scale;
            map.opacity_logits[*slot] = g.opacity_logit;
            map.colors[*slot] = g.color;
            map.created_by_keyframe[*slot] = *kf;
            map.observation_count[*slot] = *obs;
        }
    }
    let mut new_index = vec![usize::MAX; n];
    let mut w = 0;
    for (i, &k) in keep.iter().enumerate() {
        if k {
            new_index[i] = w;
            w += 1;
        }
    }
    report.changed = replaced
        .iter()
        .filter(|(slot, ..)| keep[*slot])
        .map(|(slot, ..)| new_index[*slot])
        .collect();
    report.changed.sort_unstable();
    report.changed.dedup();
    report.removed = map.retain(&keep)?;
    report.keep = keep;
    tracing::debug!(
        removed = report.removed,
        merged_groups = report.merged_groups,
        merged_away = report.merged_away,
        dropped = report.dropped,
        remaining = map.len(),
        "coarsened the map"
    );
    Ok(report)
}

/// One pool entry while merging: its slot, current parameters, usefulness and bookkeeping.
struct Entry {
    slot: usize,
    g: Gaussian,
    u: f32,
    rank: usize,
    kf: u32,
    obs: u32,
    alive: bool,
    merged: bool,
}

#[allow(clippy::too_many_arguments)]
fn merge_pool(
    map: &GaussianMap,
    pool: &[usize],
    u: &[f32],
    removals: usize,
    rounds: u8,
    keep: &mut [bool],
    replaced: &mut Vec<(usize, Gaussian, u32, u32)>,
    report: &mut CoarsenReport,
) {
    let mut entries: Vec<Entry> = pool
        .iter()
        .enumerate()
        .filter_map(|(rank, &i)| {
            let g = map.get(i)?;
            let ok = g.validate(i).is_ok();
            ok.then(|| Entry {
                slot: i,
                g,
                u: u[i],
                rank,
                kf: map.created_by_keyframe[i],
                obs: map.observation_count[i],
                alive: true,
                merged: false,
            })
        })
        .collect();
    if entries.len() < 2 {
        return;
    }
    let mut sigmas: Vec<f32> = entries
        .iter()
        .map(|e| e.g.log_scale.iter().fold(f32::MIN, |a, &b| a.max(b)).exp())
        .collect();
    sigmas.sort_by(f32::total_cmp);
    let base = 2.0 * f64::from(sigmas[sigmas.len() / 2]);
    let mut keyed: Vec<([i64; 3], usize, usize)> = Vec::with_capacity(entries.len());
    'rounds: for round in 0..rounds {
        let side = base * f64::from(round).exp2();
        keyed.clear();
        for (k, e) in entries.iter().enumerate().filter(|(_, e)| e.alive) {
            if let Some(c) = cube(&e.g.mean, side) {
                keyed.push((c, e.rank, k));
            }
        }
        keyed.sort_unstable();
        // Groups of two or more, least useful (lowest rank) first.
        let mut groups: Vec<(usize, std::ops::Range<usize>)> = Vec::new();
        let mut s = 0;
        while s < keyed.len() {
            let mut t = s + 1;
            while t < keyed.len() && keyed[t].0 == keyed[s].0 {
                t += 1;
            }
            if t - s >= 2 {
                let min_rank = keyed[s..t].iter().map(|k| k.1).min().unwrap_or(usize::MAX);
                groups.push((min_rank, s..t));
            }
            s = t;
        }
        groups.sort_by_key(|g| g.0);
        for (_, range) in groups {
            let need = removals - report.merged_away;
            if need == 0 {
                break 'rounds;
            }
            let mut members: Vec<usize> = keyed[range].iter().map(|k| k.2).collect();
            // Within a group, the least useful merge first; stop at what is still needed.
            members.sort_by_key(|&k| entries[k].rank);
            members.truncate(need + 1);
            let gs: Vec<Gaussian> = members.iter().map(|&k| entries[k].g).collect();
            let Ok(merged) = merge_gaussians(&gs) else {
                continue;
            };
            let Some(&best) = members.iter().max_by(|&&a, &&b| {
                entries[a]
                    .u
                    .total_cmp(&entries[b].u)
                    .then(entries[b].rank.cmp(&entries[a].rank))
            }) else {
                continue;
            };
            let obs = members.iter().map(|&k| entries[k].obs).max().unwrap_or(0);
            for &k in &members {
                if k != best {
                    entries[k].alive = false;
                    keep[entries[k].slot] = false;
                }
            }
            let e = &mut entries[best];
            e.g = merged;
            e.obs = obs;
            e.merged = true;
            report.merged_groups += 1;
            report.merged_away += members.len() - 1;
        }
        if report.merged_away >= removals {
            break;
        }
    }
    replaced.extend(
        entries
            .iter()
            .filter(|e| e.alive && e.merged)
            .map(|e| (e.slot, e.g, e.kf, e.obs)),
    );
}

fn cube(mean: &[f32; 3], side: f64) -> Option<[i64; 3]> {
    let mut c = [0i64; 3];
    for (o, &x) in c.iter_mut().zip(mean) {
        let q = (f64::from(x) / side).floor();
        if !(q.is_finite() && q.abs() < 9.0e15) {
            return None;
        }
        *o = q as i64;
    }
    Some(c)
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

fn logit(p: f32) -> f32 {
    (p / (1.0 - p)).ln()
}

/// Smallest and largest opacity a merge produces.
const MERGED_OPACITY_RANGE: (f32, f32) = (1e-3, 0.99);

/// World covariance `R diag(exp(2 s)) R^T` of `g`, `None` for a degenerate quaternion.
pub fn covariance(g: &Gaussian) -> Option<Matrix3<f64>> {
    let q = g.rotation_wxyz.map(f64::from);
    let r = So3::from_quaternion_wxyz(q).ok()?;
    let d = Matrix3::from_diagonal(&Vector3::from(
        g.log_scale.map(|s| (2.0 * f64::from(s)).exp()),
    ));
    let m = r.matrix();
    Some(m * d * m.transpose())
}

/// Footprint area up to pi: product of the two largest standard deviations.
fn area(log_scale: &[f32; 3]) -> f64 {
    let mut s = log_scale.map(f64::from);
    s.sort_by(f64::total_cmp);
    (s[1] + s[2]).exp()
}

/// The one Gaussian that moment-matches `members` (module docs).
///
/// # Errors
/// [`Error::Degenerate`] for no member or no positive weight; [`Error::InvalidInput`] for an
/// invalid member.
pub fn merge_gaussians(members: &[Gaussian]) -> Result<Gaussian> {
    if members.is_empty() {
        return Err(Error::degenerate("Gaussian merge", "no member"));
    }
    let mut covs = Vec::with_capacity(members.len());
    let mut weights = Vec::with_capacity(members.len());
    for (i, g) in members.iter().enumerate() {
        g.validate(i)?;
        let Some(c) = covariance(g) else {
            return Err(Error::invalid(
                format!("Gaussian merge member {i}"),
                "degenerate quaternion",
            ));
        };
        covs.push(c);
        weights.push(f64::from(sigmoid(g.opacity_logit)) * area(&g.log_scale));
    }
    let total: f64 = weights.iter().sum();
    if !(total.is_finite() && total > 0.0) {
        return Err(Error::degenerate(
            "Gaussian merge",
            format!("total weight {total} is not positive"),
        ));
    }
    let mut mu = Vector3::zeros();
    let mut color = [0.0f64; 3];
    for (g, &w) in members.iter().zip(&weights) {
        mu += Vector3::from(g.mean.map(f64::from)) * (w / total);
        for (c, &v) in color.iter_mut().zip(&g.color) {
            *c += f64::from(v) * w / total;
        }
    }
    let mut sigma = Matrix3::zeros();
    for ((g, c), &w) in members.iter().zip(&covs).zip(&weights) {
        let d = Vector3::from(g.mean.map(f64::from)) - mu;
        sigma += (c + d * d.transpose()) * (w / total);
    }
    let sigma = (sigma + sigma.transpose()) * 0.5;
    let eig = sigma.symmetric_eigen();
    let mut basis = eig.eigenvectors;
    if basis.determinant() < 0.0 {
        basis.set_column(2, &(-basis.column(2)));
    }
    let max_ls = f64::from(MAX_ABS_LOG_SCALE);
    let log_scale = [0, 1, 2].map(|k| {
        let var = eig.eigenvalues[k].max(f64::MIN_POSITIVE);
        (0.5 * var.ln()).clamp(-max_ls, max_ls) as f32
    });
    let q = So3::from_matrix_unchecked(&basis).quaternion_wxyz();
    let a_merged = area(&log_scale);
    let mut log_transmit = 0.0f64;
    for g in members {
        let alpha = f64::from(sigmoid(g.opacity_logit)).min(0.999_999);
        log_transmit += (1.0 - alpha).ln() * area(&g.log_scale) / a_merged;
    }
    let alpha = (1.0 - log_transmit.exp()) as f32;
    let alpha = alpha.clamp(MERGED_OPACITY_RANGE.0, MERGED_OPACITY_RANGE.1);
    let merged = Gaussian {
        mean: [mu.x as f32, mu.y as f32, mu.z as f32],
        rotation_wxyz: q.map(|v| v as f32),
        log_scale,
        opacity_logit: logit(alpha),
        color: color.map(|v| v as f32),
    };
    merged.validate(0)?;
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gaussians::MapBudget;

    fn g(mean: [f32; 3], log_scale: [f32; 3], q: [f32; 4], alpha: f32, c: f32) -> Gaussian {
        Gaussian {
            mean,
            rotation_wxyz: q,
            log_scale,
            opacity_logit: logit(alpha),
            color: [c, 0.5 * c, 1.0 - c],
        }
    }

    /// SplitMix64 uniform and Box-Muller normal, for the Monte-Carlo reference.
    struct Rng(u64);
    impl Rng {
        fn u(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn n(&mut self) -> f64 {
            let u1 = 1.0 - self.u();
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * self.u()).cos()
        }
    }

    #[test]
    fn merge_matches_monte_carlo_moments_of_the_mixture() {
        let s = 0.5f32.sqrt();
        let members = [
            g(
                [0.0, 0.0, 1.0],
                [-1.0, -2.0, -3.0],
                [1.0, 0.0, 0.0, 0.0],
                0.8,
                0.2,
            ),
            g(
                [0.4, 0.1, 1.2],
                [-1.5, -1.2, -2.5],
                [s, 0.0, s, 0.0],
                0.5,
                0.9,
            ),
            g(
                [0.1, -0.3, 0.9],
                [-2.0, -2.0, -0.8],
                [0.9, 0.3, -0.2, 0.1],
                0.3,
                0.5,
            ),
        ];
        let merged = merge_gaussians(&members).unwrap();
        // Independent reference: sample the weighted mixture.
        let w: Vec<f64> = members
            .iter()
            .map(|m| f64::from(sigmoid(m.opacity_logit)) * area(&m.log_scale))
            .collect();
        let total: f64 = w.iter().sum();
        let chol: Vec<_> = members
            .iter()
            .map(|m| covariance(m).unwrap().cholesky().unwrap().l())
            .collect();
        let mut rng = Rng(5);
        let n = 400_000;
        let mut sum = Vector3::zeros();
        let mut sum2 = Matrix3::zeros();
        for _ in 0..n {
            let mut pick = rng.u() * total;
            let mut k = 0;
            while k + 1 < members.len() && pick >= w[k] {
                pick -= w[k];
                k += 1;
            }
            let z = Vector3::new(rng.n(), rng.n(), rng.n());
            let x = Vector3::from(members[k].mean.map(f64::from)) + chol[k] * z;
            sum += x;
            sum2 += x * x.transpose();
        }
        let mean = sum / n as f64;
        let cov = sum2 / n as f64 - mean * mean.transpose();
        let got_mean = Vector3::from(merged.mean.map(f64::from));
        let got_cov = covariance(&merged).unwrap();
        println!(
            "merge vs Monte-Carlo ({n} samples): |dmean| {:.2e}, max |dcov| {:.2e} (cov max {:.2e})",
            (got_mean - mean).norm(),
            (got_cov - cov).abs().max(),
            cov.abs().max()
        );
        assert!((got_mean - mean).norm() < 2e-3);
        assert!((got_cov - cov).abs().max() < 0.01 * cov.abs().max());
        // Colour is the weighted mean.
        let c0: f64 = members
            .iter()
            .zip(&w)
            .map(|(m, w)| f64::from(m.color[0]) * w / total)
            .sum();
        assert!((f64::from(merged.color[0]) - c0).abs() < 1e-6);
    }

    #[test]
    fn merging_copies_keeps_the_shape_and_composes_opacity() {
        let s = 0.5f32.sqrt();
        let a = g(
            [1.0, 2.0, 3.0],
            [-1.0, -2.0, -3.0],
            [s, 0.0, 0.0, s],
            0.6,
            0.3,
        );
        let m = merge_gaussians(&[a, a]).unwrap();
        let (ca, cm) = (covariance(&a).unwrap(), covariance(&m).unwrap());
        assert!((ca - cm).abs().max() < 1e-6 * ca.abs().max());
        assert_eq!(m.mean, a.mean);
        let alpha = sigmoid(m.opacity_logit);
        assert!((alpha - (1.0 - 0.4 * 0.4)).abs() < 1e-5, "{alpha}");
        // A single member is reproduced.
        let one = merge_gaussians(&[a]).unwrap();
        assert!((sigmoid(one.opacity_logit) - 0.6).abs() < 1e-5);
        assert!((covariance(&one).unwrap() - ca).abs().max() < 1e-6 * ca.abs().max());
    }

    #[test]
    fn tiling_pieces_keep_their_opacity() {
        // Two flat discs side by side (sigma 1 x 1 x 0.01, 2 apart): the merged footprint is about
        // twice the area, so the opacity stays near the members'.
        let id = [1.0, 0.0, 0.0, 0.0];
        let ls = [0.0, 0.0, (0.01f32).ln()];
        let a = g([-1.0, 0.0, 0.0], ls, id, 0.5, 0.5);
        let b = g([1.0, 0.0, 0.0], ls, id, 0.5, 0.5);
        let m = merge_gaussians(&[a, b]).unwrap();
        let alpha = sigmoid(m.opacity_logit);
        // Merged sigmas sqrt(2) x 1: area ratio 1/sqrt(2) per member, alpha = 1 - 0.5^sqrt(2).
        let want = 1.0 - 0.5f32.powf(2.0f32.sqrt());
        assert!((alpha - want).abs() < 1e-4, "{alpha} vs {want}");
        let mut s = m.log_scale.map(|v| v.exp());
        s.sort_by(f32::total_cmp);
        assert!((s[2] - 2.0f32.sqrt()).abs() < 1e-4 && (s[1] - 1.0).abs() < 1e-4);
        assert!(merge_gaussians(&[]).is_err());
    }

    fn grid_map(n_side: usize) -> GaussianMap {
        let mut map = GaussianMap::new();
        for i in 0..n_side {
            for j in 0..n_side {
                let gs = g(
                    [i as f32 * 0.1, j as f32 * 0.1, 5.0],
                    [-3.0; 3],
                    [1.0, 0.0, 0.0, 0.0],
                    0.2 + 0.6 * ((i * 7 + j * 3) % 10) as f32 / 10.0,
                    0.5,
                );
                map.push(gs, (i % 5) as u32).unwrap();
            }
        }
        map
    }

    #[test]
    fn coarsen_removes_exactly_and_prefers_useless_and_far() {
        let mut map = grid_map(20);
        for (i, o) in map.observation_count.iter_mut().enumerate() {
            *o = (i % 4) as u32;
        }
        let before = map.clone();
        let centres = [[0.0, 0.0, 5.0]];
        let inputs = CoarsenInputs {
            window_centres_w: &centres,
            distance_scale: 1.0,
        };
        let u = usefulness(&before, &inputs).unwrap();
        let report = coarsen(&mut map, 150, &inputs, &CoarsenConfig::default()).unwrap();
        assert_eq!(map.len(), 250);
        assert_eq!(report.removed, 150);
        assert_eq!(report.merged_away + report.dropped, 150);
        assert!(report.merged_groups > 0 && report.merged_away > 0);
        map.validate().unwrap();
        // Everything removed came from the least useful pool (4 x 150 = 600 > 400: all), but the
        // removed ones are on average far less useful than the kept ones.
        let mean = |keep: bool| {
            let v: Vec<f32> = (0..400)
                .filter(|&i| report.keep[i] == keep)
                .map(|i| u[i])
                .collect();
            v.iter().sum::<f32>() / v.len() as f32
        };
        assert!(
            mean(false) < 0.7 * mean(true),
            "{} vs {}",
            mean(false),
            mean(true)
        );
        // Unchanged survivors are bit-identical; changed ones are listed.
        let mut w = 0;
        for i in 0..400 {
            if report.keep[i] {
                if !report.changed.contains(&w) {
                    assert_eq!(map.get(w), before.get(i));
                }
                w += 1;
            }
        }
        assert!(!report.changed.is_empty() && report.changed.len() <= report.merged_groups);
    }

    #[test]
    fn drop_only_and_fit_to_gate() {
        let mut map = grid_map(10);
        let inputs = CoarsenInputs {
            window_centres_w: &[],
            distance_scale: 1.0,
        };
        let cfg = CoarsenConfig {
            merge: false,
            ..CoarsenConfig::default()
        };
        let u = usefulness(&map, &inputs).unwrap();
        let mut sorted = u.clone();
        sorted.sort_by(f32::total_cmp);
        let r = coarsen(&mut map.clone(), 30, &inputs, &cfg).unwrap();
        assert_eq!((r.dropped, r.merged_away), (30, 0));
        for (i, &k) in r.keep.iter().enumerate() {
            if !k {
                assert!(u[i] <= sorted[29]);
            }
        }
        // 100 Gaussians, 64 + 80 extra bytes each, a budget of 90 by bytes: 25 incoming need 35 out.
        let gate = BudgetGate::new(MapBudget::new(1000, 90 * 144)).with_extra_bytes(80);
        let r = coarsen_to_fit(&mut map, &gate, 25, &inputs, &CoarsenConfig::default()).unwrap();
        assert_eq!(r.removed, 35);
        assert_eq!(map.len(), 65);
        gate.check_insert(&map, 25).unwrap();
        assert!(gate.check_insert(&map, 26).is_err());
        // Nothing to do when it fits; an impossible batch is an error and changes nothing.
        let r = coarsen_to_fit(&mut map, &gate, 25, &inputs, &cfg).unwrap();
        assert_eq!(r.removed, 0);
        let before = map.clone();
        assert!(coarsen_to_fit(&mut map, &gate, 91, &inputs, &cfg).is_err());
        assert_eq!(map, before);
        assert!(
            usefulness(
                &map,
                &CoarsenInputs {
                    window_centres_w: &[],
                    distance_scale: 0.0
                }
            )
            .is_err()
        );
    }

    #[test]
    fn coarsen_is_deterministic() {
        let inputs = CoarsenInputs {
            window_centres_w: &[[1.0, 1.0, 4.0]],
            distance_scale: 2.0,
        };
        let mut a = grid_map(15);
        let mut b = grid_map(15);
        let ra = coarsen(&mut a, 77, &inputs, &CoarsenConfig::default()).unwrap();
        let rb = coarsen(&mut b, 77, &inputs, &CoarsenConfig::default()).unwrap();
        assert_eq!(a, b);
        assert_eq!(ra, rb);
    }
}
