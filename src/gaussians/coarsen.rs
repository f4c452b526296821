//! Coarsening: make room under the [`MapBudget`](super::MapBudget) by merging, then dropping, the
//! least useful Gaussians, so that an insertion or a densification never takes the map past it.
//!
//! # Usefulness
//! `u_i = opacity_i * (1 + observations_i) / (1 + d_i / distance_scale)`, where `d_i` is the
//! distance from the Gaussian's mean to the nearest window camera centre: faint Gaussians that few
//! keyframes see, far from where the camera is now, go first: they contribute least to the
//! renders of the window being optimised. The `+1` keeps the observation count from zeroing every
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
mod tests;
