//! One `Setup` per membership epoch of a run (`membership`): what a process needs to switch
//! at each boundary.

use crate::protocol::membership::{Decision, Membership};
use crate::protocol::scenario::{ScenarioError, Setup};
use std::sync::Arc;

/// The setups of a run's epochs, in order (one for a fixed graph): what a process needs to
/// switch at each boundary.
#[derive(Clone)]
pub struct EpochSetups {
    setups: Vec<Arc<Setup>>,
}

impl EpochSetups {
    /// `base` is the scenario's setup; with a fixed membership it is the one setup.
    pub fn new(base: Arc<Setup>, membership: &Membership) -> Result<EpochSetups, ScenarioError> {
        if membership.is_fixed() && base.n() == membership.universe() {
            return Ok(EpochSetups { setups: vec![base] });
        }
        // The scenario's ids stay in the universe even when one is removed from iteration 1.
        let u = membership.universe().max(base.n());
        let setups = membership
            .epochs()
            .iter()
            .map(|e| base.for_epoch(e, u).map(std::sync::Arc::new))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(EpochSetups { setups })
    }

    /// The epochs of `base`'s scenario (its schedule) with a deployed run's `decisions`
    /// applied, and the membership they come from (what membership.jsonl records).
    pub fn decided(
        base: Arc<Setup>,
        decisions: &[Decision],
    ) -> Result<(EpochSetups, Membership), ScenarioError> {
        let m = base.spec.membership_decided(decisions)?;
        Ok((EpochSetups::new(base, &m)?, m))
    }

    /// The setup iteration t runs under (the first one for t = 0).
    pub fn at(&self, t: u64) -> &Arc<Setup> {
        &self.setups[self.index_at(t)]
    }

    /// The index of the epoch iteration t runs under.
    pub fn index_at(&self, t: u64) -> usize {
        self.setups
            .partition_point(|s| s.first <= t)
            .saturating_sub(1)
    }

    /// The epochs that begin after iteration `t` and up to iteration `now`, in order: the
    /// switches a process restored after `t` makes to reach `now`'s epoch.
    pub fn begun_between(&self, t: u64, now: u64) -> impl Iterator<Item = &Arc<Setup>> {
        self.setups
            .iter()
            .skip(1)
            .filter(move |s| s.first > t && s.first <= now)
    }

    /// The first iteration of the epoch after the one of iteration t, if there is one.
    pub fn next_boundary(&self, t: u64) -> Option<u64> {
        self.setups.get(self.index_at(t) + 1).map(|s| s.first)
    }

    /// The setup of the epoch that begins at iteration t, if one does (t >= 2).
    pub fn beginning_at(&self, t: u64) -> Option<&Arc<Setup>> {
        self.setups.iter().skip(1).find(|s| s.first == t)
    }

    pub fn all(&self) -> &[Arc<Setup>] {
        &self.setups
    }

    /// The ids of the universe.
    pub fn universe(&self) -> usize {
        self.setups[0].n()
    }

    pub fn is_fixed(&self) -> bool {
        self.setups.len() == 1
    }

    /// The agents `id` neighbours in some epoch (their resend requests concern it).
    pub fn neighbours_ever(&self, id: usize) -> Vec<usize> {
        let mut l: Vec<usize> = self
            .setups
            .iter()
            .filter(|s| id < s.n())
            .flat_map(|s| s.graph.neighbours(id).to_vec())
            .collect();
        l.sort_unstable();
        l.dedup();
        l
    }

    /// The last iteration (of 1..=total) in which `id` is a member, if any: the iteration of
    /// its final status.
    pub fn last_iteration(&self, id: usize, total: u64) -> Option<u64> {
        let mut last = None;
        for (k, s) in self.setups.iter().enumerate() {
            let end = self
                .setups
                .get(k + 1)
                .map_or(total, |n| n.first - 1)
                .min(total);
            if s.is_member(id) && s.first <= end {
                last = Some(end);
            }
        }
        last
    }
}
