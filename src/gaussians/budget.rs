//! The map's memory budget and the one gate every growth of the map goes through.
//!
//! A Gaussian costs more than its 64 bytes in [`GaussianMap`]: the optimiser keeps two moments per
//! parameter and a step count, the rasterizer keeps gradients, the GPU backend mirrors everything
//! (twice, for snapshots). Those owners state their per-Gaussian bytes; the [`BudgetGate`] adds them
//! to the map's own and refuses an insertion that would take the map past either limit. Insertion
//! and densification (mapping) call [`BudgetGate::insert`] or check [`BudgetGate::check_insert`]
//! first and coarsen when it fails, so the map never exceeds the budget. The count is over
//! elements, not `Vec` capacity, so the same inputs give the same decisions on every machine.

use std::ops::Range;

use super::map::{Gaussian, GaussianMap};
use crate::error::{Error, Result};

/// Limits on the map's size. Both apply; the tighter one wins.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapBudget {
    /// Most Gaussians the map may hold.
    pub max_gaussians: usize,
    /// Most bytes the map may cost, counting the per-Gaussian bytes that live elsewhere (see
    /// [`BudgetGate::extra_bytes_per_gaussian`]).
    pub max_bytes: u64,
}

impl MapBudget {
    /// No limit on either count or bytes.
    pub const UNLIMITED: MapBudget = MapBudget {
        max_gaussians: usize::MAX,
        max_bytes: u64::MAX,
    };

    /// A budget of at most `max_gaussians` Gaussians and `max_bytes` bytes.
    pub fn new(max_gaussians: usize, max_bytes: u64) -> Self {
        Self {
            max_gaussians,
            max_bytes,
        }
    }
}

impl Default for MapBudget {
    fn default() -> Self {
        Self::UNLIMITED
    }
}

/// A [`MapBudget`] plus what each Gaussian costs outside the map: the gate growth goes through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BudgetGate {
    budget: MapBudget,
    extra_bytes_per_gaussian: u64,
}

impl BudgetGate {
    /// A gate for `budget`, with no bytes outside the map stated yet.
    pub fn new(budget: MapBudget) -> Self {
        Self {
            budget,
            extra_bytes_per_gaussian: 0,
        }
    }

    /// Adds the per-Gaussian bytes one more owner keeps (e.g. `GaussianAdam::bytes_per_gaussian`,
    /// a GPU mirror's stride); saturating.
    pub fn with_extra_bytes(mut self, bytes_per_gaussian: u64) -> Self {
        self.extra_bytes_per_gaussian = self
            .extra_bytes_per_gaussian
            .saturating_add(bytes_per_gaussian);
        self
    }

    /// This gate with its Gaussian count limited to at most `max_gaussians` (the bytes limit
    /// stays): a tighter cap for one source of growth.
    pub fn capped(mut self, max_gaussians: usize) -> Self {
        self.budget.max_gaussians = self.budget.max_gaussians.min(max_gaussians);
        self
    }

    /// The budget enforced.
    pub fn budget(&self) -> MapBudget {
        self.budget
    }

    /// Per-Gaussian bytes stated to live outside the map.
    pub fn extra_bytes_per_gaussian(&self) -> u64 {
        self.extra_bytes_per_gaussian
    }

    /// Everything one Gaussian costs: the map's own bytes plus the stated extra.
    pub fn bytes_per_gaussian(&self) -> u64 {
        GaussianMap::BYTES_PER_GAUSSIAN.saturating_add(self.extra_bytes_per_gaussian)
    }

    /// Bytes the map costs now under this gate's accounting.
    pub fn bytes_used(&self, map: &GaussianMap) -> u64 {
        map.size_in_bytes(self.extra_bytes_per_gaussian)
    }

    /// The largest map size both limits allow.
    pub fn max_gaussians(&self) -> usize {
        let by_bytes = self.budget.max_bytes / self.bytes_per_gaussian();
        let by_bytes = usize::try_from(by_bytes).unwrap_or(usize::MAX);
        self.budget.max_gaussians.min(by_bytes)
    }

    /// How many more Gaussians fit (0 when the map is already at or above the limit, e.g. after
    /// the budget was lowered).
    pub fn headroom(&self, map: &GaussianMap) -> usize {
        self.max_gaussians().saturating_sub(map.len())
    }

    /// How many Gaussians must be removed before `n` more fit (0 when they fit now); the
    /// coarsening target for mapping.
    pub fn excess(&self, map: &GaussianMap, n: usize) -> usize {
        map.len()
            .saturating_add(n)
            .saturating_sub(self.max_gaussians())
    }

    /// Whether `n` more Gaussians fit.
    ///
    /// # Errors
    /// [`Error::BudgetExceeded`] with `what = "gaussians"` (count limit) or `"bytes"` (byte
    /// limit), the requested total and the limit.
    pub fn check_insert(&self, map: &GaussianMap, n: usize) -> Result<()> {
        let requested = map.len().saturating_add(n);
        if requested > self.budget.max_gaussians {
            return Err(Error::BudgetExceeded {
                what: "gaussians".into(),
                requested: requested as u64,
                limit: self.budget.max_gaussians as u64,
            });
        }
        let requested_bytes = (requested as u64).saturating_mul(self.bytes_per_gaussian());
        if requested_bytes > self.budget.max_bytes {
            return Err(Error::BudgetExceeded {
                what: "bytes".into(),
                requested: requested_bytes,
                limit: self.budget.max_bytes,
            });
        }
        Ok(())
    }

    /// Appends `gaussians` (created by `keyframe`) if they are all valid and all fit; all or
    /// nothing. Returns their indices. The only insertion path mapping code uses.
    ///
    /// # Errors
    /// [`Error::BudgetExceeded`] as [`BudgetGate::check_insert`], or [`Error::InvalidInput`] for an
    /// invalid Gaussian; the map is unchanged either way.
    pub fn insert(
        &self,
        map: &mut GaussianMap,
        gaussians: &[Gaussian],
        keyframe: u32,
    ) -> Result<Range<usize>> {
        self.check_insert(map, gaussians.len())?;
        map.extend_from_slice(gaussians, keyframe)
    }
}

impl GaussianMap {
    /// Whether `n` more Gaussians fit under `gate`; see [`BudgetGate::check_insert`].
    ///
    /// # Errors
    /// [`Error::BudgetExceeded`].
    pub fn try_reserve_insert(&self, n: usize, gate: &BudgetGate) -> Result<()> {
        gate.check_insert(self, n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn g(k: f32) -> Gaussian {
        Gaussian {
            mean: [k, 0.0, 1.0],
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            log_scale: [-2.0; 3],
            opacity_logit: 0.0,
            color: [0.5; 3],
        }
    }

    fn batch(n: usize) -> Vec<Gaussian> {
        (0..n).map(|i| g(i as f32)).collect()
    }

    #[test]
    fn count_limit_is_enforced_exactly() {
        let gate = BudgetGate::new(MapBudget::new(10, u64::MAX));
        let mut map = GaussianMap::new();
        assert_eq!(gate.insert(&mut map, &batch(6), 0).unwrap(), 0..6);
        assert_eq!(gate.headroom(&map), 4);
        assert_eq!(gate.excess(&map, 7), 3);
        let err = gate.insert(&mut map, &batch(5), 1).unwrap_err();
        match err {
            Error::BudgetExceeded {
                what,
                requested,
                limit,
            } => {
                assert_eq!((what.as_str(), requested, limit), ("gaussians", 11, 10));
            }
            other => panic!("unexpected {other}"),
        }
        assert_eq!(map.len(), 6);
        gate.insert(&mut map, &batch(4), 1).unwrap();
        assert_eq!(map.len(), 10);
        assert_eq!(gate.headroom(&map), 0);
        assert!(map.try_reserve_insert(1, &gate).is_err());
        map.try_reserve_insert(0, &gate).unwrap();
    }

    #[test]
    fn byte_limit_counts_extra_bytes() {
        // 64 own + 116 (Adam) + 64 (a GPU mirror) = 244 bytes per Gaussian.
        let gate = BudgetGate::new(MapBudget::new(usize::MAX, 244 * 5 + 243))
            .with_extra_bytes(116)
            .with_extra_bytes(64);
        assert_eq!(gate.bytes_per_gaussian(), 244);
        assert_eq!(gate.max_gaussians(), 5);
        let mut map = GaussianMap::new();
        gate.insert(&mut map, &batch(5), 0).unwrap();
        assert_eq!(gate.bytes_used(&map), 244 * 5);
        let err = gate.insert(&mut map, &batch(1), 0).unwrap_err();
        assert!(
            matches!(&err, Error::BudgetExceeded { what, requested: 1464, limit: 1463 } if what == "bytes"),
            "{err}"
        );
        assert_eq!(map.len(), 5);
        // Without the extra bytes the same byte budget would admit more: the accounting matters.
        let own_only = BudgetGate::new(gate.budget());
        assert_eq!(own_only.max_gaussians(), (244 * 5 + 243) / 64);
    }

    #[test]
    fn gate_never_lets_scripted_growth_exceed_the_budget() {
        let gate = BudgetGate::new(MapBudget::new(1000, 1000 * 200)).with_extra_bytes(136);
        let mut map = GaussianMap::new();
        let mut refused = 0;
        for step in 0..50 {
            let n = 17 + (step * 37) % 61;
            match gate.insert(&mut map, &batch(n), step as u32) {
                Ok(_) => {}
                Err(Error::BudgetExceeded { .. }) => {
                    refused += 1;
                    // Coarsen as mapping would: drop the oldest until the batch fits.
                    let drop = gate.excess(&map, n);
                    let keep: Vec<bool> = (0..map.len()).map(|i| i >= drop).collect();
                    map.retain(&keep).unwrap();
                    gate.insert(&mut map, &batch(n), step as u32).unwrap();
                }
                Err(other) => panic!("unexpected {other}"),
            }
            assert!(map.len() <= 1000);
            assert!(gate.bytes_used(&map) <= 200_000);
        }
        assert!(refused > 0);
    }

    #[test]
    fn invalid_gaussian_is_refused_even_when_it_fits() {
        let gate = BudgetGate::new(MapBudget::UNLIMITED);
        let mut map = GaussianMap::new();
        let mut gs = batch(3);
        gs[1].rotation_wxyz = [0.0; 4];
        assert!(matches!(
            gate.insert(&mut map, &gs, 0),
            Err(Error::InvalidInput { .. })
        ));
        assert!(map.is_empty());
        assert!(gate.max_gaussians() >= 1 << 50);
    }

    #[test]
    fn lowered_budget_reports_excess_without_underflow() {
        let mut map = GaussianMap::new();
        BudgetGate::new(MapBudget::UNLIMITED)
            .insert(&mut map, &batch(8), 0)
            .unwrap();
        let tight = BudgetGate::new(MapBudget::new(5, u64::MAX));
        assert_eq!(tight.headroom(&map), 0);
        assert_eq!(tight.excess(&map, 0), 3);
        assert_eq!(tight.excess(&map, 2), 5);
        assert!(tight.check_insert(&map, 0).is_err());
    }
}
