//! `[learner.actor_average]` on candle variables (SAC's reference engine and TD3): the running
//! average of the actor's weights, its place in the saved state (the `actor_average` group
//! under the actor's tensor names, and the number of actors in it as `average.count` in the
//! `optimizer` group), and its restore, checked and staged before anything changes. The fused
//! engine keeps the same average over its flat parameters (`fused::FusedSac`) and restores it
//! through the reference's.

use std::collections::{BTreeMap, HashMap};

use alsac_common::config::ActorAverage;
use alsac_common::nets::candle::{DType, Device, Tensor, Var};
use alsac_common::nets::candle_nn::VarMap;

use crate::algorithm::{
    check_vars, export, hard_update, load_vars, pairs, polyak, AlgorithmError, AlgorithmState,
    CandleError,
};

/// The saved state's group of the averaged actor (`actor_average.safetensors` in a checkpoint).
pub const GROUP: &str = "actor_average";
/// The `optimizer` group's tensor of the number of actors averaged (two u32 words, high first).
pub const COUNT: &str = "average.count";

/// The count as a saved tensor.
pub(crate) fn count_tensor(n: u64) -> Result<Tensor, CandleError> {
    Tensor::new(&[(n >> 32) as u32, n as u32], &Device::Cpu)
}

/// A saved average's tensors by name, and the number of actors in it.
type Saved<'a> = (&'a HashMap<String, Tensor>, u64);

/// The saved average and its count, or `None` when the state has none; an average without
/// its count, or a count of another form, is an error naming it.
fn saved(state: &AlgorithmState) -> Result<Option<Saved<'_>>, AlgorithmError> {
    let Some(tensors) = state.groups.get(GROUP) else {
        return Ok(None);
    };
    let missing = || AlgorithmError::Missing {
        group: "optimizer".into(),
        tensor: COUNT.into(),
    };
    let t = state
        .groups
        .get("optimizer")
        .and_then(|o| o.get(COUNT))
        .ok_or_else(missing)?;
    if t.dtype() != DType::U32 || t.dims() != [2] {
        return Err(AlgorithmError::Shape {
            group: "optimizer".into(),
            tensor: COUNT.into(),
            expected: vec![2],
            found: t.dims().to_vec(),
        });
    }
    let w = t.to_vec1::<u32>()?;
    Ok(Some((tensors, (u64::from(w[0]) << 32) | u64::from(w[1]))))
}

/// The averaged actor of a candle engine, absent until the first averaged update.
pub(crate) struct CandleAverage {
    schedule: Option<ActorAverage>,
    /// The average's variables, and (actor, average) pairs for the update.
    avg: Option<(VarMap, Vec<(Var, Var)>)>,
    /// Actors averaged so far.
    count: u64,
}

/// An average read from a saved state, not yet in place.
pub(crate) struct Staged(Option<(VarMap, u64)>);

/// A map with the variables of `map`, copied, under the same names.
fn copy_map(map: &VarMap) -> Result<VarMap, CandleError> {
    let copy = VarMap::new();
    {
        let poisoned = || CandleError::Msg("VarMap lock poisoned".into());
        let src = map.data().lock().map_err(|_| poisoned())?;
        let mut dst = copy.data().lock().map_err(|_| poisoned())?;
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
            count: 0,
        }
    }

    /// The average's variables, once there is one.
    pub(crate) fn vars(&self) -> Option<&VarMap> {
        self.avg.as_ref().map(|(m, _)| m)
    }

    /// Actors averaged so far.
    pub(crate) fn count(&self) -> u64 {
        self.count
    }

    /// Averages `actor` in after the update that brought the count to `updates`.
    pub(crate) fn after_update(&mut self, actor: &VarMap, updates: u64) -> Result<(), CandleError> {
        let Some(rate) = self.schedule.and_then(|s| s.rate(updates, self.count)) else {
            return Ok(());
        };
        match &self.avg {
            None => {
                let map = copy_map(actor)?;
                let p = pairs(actor, &map)?;
                self.avg = Some((map, p));
            }
            Some((_, p)) if rate >= 1.0 => hard_update(p)?,
            Some((_, p)) => polyak(p, rate)?,
        }
        self.count += 1;
        Ok(())
    }

    /// Adds the `actor_average` group and its count (to `optimizer`) when there is an average.
    pub(crate) fn save(
        &self,
        groups: &mut BTreeMap<String, HashMap<String, Tensor>>,
    ) -> Result<(), CandleError> {
        if let Some((map, _)) = &self.avg {
            let mut tensors = HashMap::new();
            export(map, "", &mut tensors)?;
            groups.insert(GROUP.to_string(), tensors);
            groups
                .entry("optimizer".to_string())
                .or_default()
                .insert(COUNT.to_string(), count_tensor(self.count)?);
        }
        Ok(())
    }

    /// Reads `state`'s average (if any, and if this engine keeps one) into new variables named
    /// as `actor`'s, checking names, shapes, types and its count; nothing of this engine changes.
    /// An engine configured without an average ignores a saved one (the learner loop warns).
    pub(crate) fn stage(
        &self,
        state: &AlgorithmState,
        actor: &VarMap,
    ) -> Result<Staged, AlgorithmError> {
        let (Some(_), Some((tensors, count))) = (self.schedule, saved(state)?) else {
            return Ok(Staged(None));
        };
        check_vars(GROUP, tensors, &[("", actor)])?;
        let map = copy_map(actor)?;
        load_vars(tensors, &[("", &map)])?;
        Ok(Staged(Some((map, count))))
    }

    /// Puts a staged average in place: none if the state had none, so that the next averaged
    /// update begins it.
    pub(crate) fn commit(&mut self, staged: Staged, actor: &VarMap) -> Result<(), CandleError> {
        (self.avg, self.count) = match staged.0 {
            Some((map, count)) => {
                let p = pairs(actor, &map)?;
                (Some((map, p)), count)
            }
            None => (None, 0),
        };
        Ok(())
    }
}
