//! `[learner.actor_average]` on candle variables (SAC's reference engine and TD3): the running
//! average of the actor's weights, its place in the saved state (the `actor_average` group,
//! the actor's tensor names), and its restore. The fused engine keeps the same average over
//! its flat parameters (`fused::FusedSac`) and restores it through the reference's.

use std::collections::{BTreeMap, HashMap};

use alsac_common::config::ActorAverage;
use alsac_common::nets::candle::{Tensor, Var};
use alsac_common::nets::candle_nn::VarMap;

use crate::algorithm::{
    check_vars, export, hard_update, load_vars, pairs, polyak, AlgorithmError, AlgorithmState,
    CandleError,
};

/// The saved state's group of the averaged actor (`actor_average.safetensors` in a checkpoint).
pub const GROUP: &str = "actor_average";

/// The averaged actor of a candle engine, absent until the first averaged update.
pub(crate) struct CandleAverage {
    schedule: Option<ActorAverage>,
    /// The average's variables, and (actor, average) pairs for the update.
    avg: Option<(VarMap, Vec<(Var, Var)>)>,
}

/// A map with the variables of `map`, copied, under the same names.
fn copy_map(map: &VarMap) -> Result<VarMap, CandleError> {
    let copy = VarMap::new();
    {
        let src = map
            .data()
            .lock()
            .map_err(|_| CandleError::Msg("VarMap lock poisoned".into()))?;
        let mut dst = copy
            .data()
            .lock()
            .map_err(|_| CandleError::Msg("VarMap lock poisoned".into()))?;
        for (name, var) in src.iter() {
            dst.insert(name.clone(), Var::from_tensor(&var.as_tensor().copy()?)?);
        }
    }
    Ok(copy)
}

impl CandleAverage {
    pub(crate) fn new(schedule: Option<ActorAverage>) -> Self {
        Self {
            schedule,
            avg: None,
        }
    }

    /// The average's variables, once there is one.
    pub(crate) fn vars(&self) -> Option<&VarMap> {
        self.avg.as_ref().map(|(m, _)| m)
    }

    /// Averages `actor` in after the update that brought the count to `updates`.
    pub(crate) fn after_update(&mut self, actor: &VarMap, updates: u64) -> Result<(), CandleError> {
        let Some(rate) = self.schedule.and_then(|s| s.rate(updates)) else {
            return Ok(());
        };
        match &self.avg {
            // The first averaged update (or one after a restore from a state without an
            // average) copies the actor.
            None => {
                let map = copy_map(actor)?;
                let p = pairs(actor, &map)?;
                self.avg = Some((map, p));
            }
            Some((_, p)) if rate >= 1.0 => hard_update(p)?,
            Some((_, p)) => polyak(p, rate)?,
        }
        Ok(())
    }

    /// Adds the `actor_average` group to `groups` when there is an average.
    pub(crate) fn save(
        &self,
        groups: &mut BTreeMap<String, HashMap<String, Tensor>>,
    ) -> Result<(), CandleError> {
        if let Some((map, _)) = &self.avg {
            let mut tensors = HashMap::new();
            export(map, "", &mut tensors)?;
            groups.insert(GROUP.to_string(), tensors);
        }
        Ok(())
    }

    /// Checks the saved average (if any) against `actor`'s variables, before anything changes.
    pub(crate) fn check(
        &self,
        state: &AlgorithmState,
        actor: &VarMap,
    ) -> Result<(), AlgorithmError> {
        match (self.schedule, state.groups.get(GROUP)) {
            (Some(_), Some(saved)) => check_vars(GROUP, saved, &[("", actor)]),
            _ => Ok(()),
        }
    }

    /// Continues from `state`'s average (checked by [`Self::check`]): none if it has none, so
    /// that the next averaged update starts it. An engine configured without an average
    /// ignores a saved one.
    pub(crate) fn restore(
        &mut self,
        state: &AlgorithmState,
        actor: &VarMap,
    ) -> Result<(), CandleError> {
        self.avg = None;
        if let (Some(_), Some(saved)) = (self.schedule, state.groups.get(GROUP)) {
            let map = copy_map(actor)?;
            load_vars(saved, &[("", &map)])?;
            let p = pairs(actor, &map)?;
            self.avg = Some((map, p));
        }
        Ok(())
    }
}
