//! The running observation statistics behind `ppo.normalize_observations`, and their place in a
//! checkpoint's `optimizer` group (`obs_stats.count`, `obs_stats.mean`, `obs_stats.m2`), so that
//! a resumed run normalises exactly as the killed one did.

use std::collections::HashMap;

use alsac_common::nets::candle::{DType, Device, Tensor};
use alsac_common::wire::OBS_DIM;

use crate::algorithm::{AlgorithmError, CandleError};

/// Where the observation statistics live in the `optimizer` group of a checkpoint.
pub(super) const OBS_STATS_PREFIX: &str = "obs_stats.";

/// The smallest std the normaliser divides by (1 cm, or 1 cm/s): a feature that has not varied
/// yet (a velocity component that is always 0) must not be scaled up without bound.
const MIN_OBS_STD: f64 = 0.01;

/// Running mean and variance of each observation feature over every state trained on
/// (Chan et al.'s parallel update, in f64), for `ppo.normalize_observations`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ObsStats {
    count: f64,
    mean: [f64; OBS_DIM],
    m2: [f64; OBS_DIM],
}

impl ObsStats {
    /// Adds a batch of observations.
    pub fn add<'a>(&mut self, obs: impl Iterator<Item = &'a [f32]>) {
        let (mut n, mut mean, mut m2) = (0.0f64, [0.0f64; OBS_DIM], [0.0f64; OBS_DIM]);
        for o in obs {
            n += 1.0;
            for i in 0..OBS_DIM {
                let x = f64::from(o[i]);
                let d = x - mean[i];
                mean[i] += d / n;
                m2[i] += d * (x - mean[i]);
            }
        }
        if n == 0.0 {
            return;
        }
        let total = self.count + n;
        for i in 0..OBS_DIM {
            let d = mean[i] - self.mean[i];
            self.mean[i] += d * n / total;
            self.m2[i] += m2[i] + d * d * self.count * n / total;
        }
        self.count = total;
    }

    /// Observations seen.
    pub fn count(&self) -> f64 {
        self.count
    }

    /// The normaliser's mean and inverse std (std at least `MIN_OBS_STD`), as f32.
    pub fn affine(&self) -> ([f32; OBS_DIM], [f32; OBS_DIM]) {
        let mut mean = [0.0f32; OBS_DIM];
        let mut inv = [1.0f32; OBS_DIM];
        if self.count > 0.0 {
            for i in 0..OBS_DIM {
                mean[i] = self.mean[i] as f32;
                let var = self.m2[i] / self.count;
                inv[i] = (1.0 / var.sqrt().max(MIN_OBS_STD)) as f32;
            }
        }
        (mean, inv)
    }

    pub(super) fn tensors(&self, dev: &Device) -> Result<HashMap<String, Tensor>, CandleError> {
        let mut out = HashMap::new();
        out.insert("count".into(), Tensor::from_slice(&[self.count], 1, dev)?);
        out.insert("mean".into(), Tensor::from_slice(&self.mean, OBS_DIM, dev)?);
        out.insert("m2".into(), Tensor::from_slice(&self.m2, OBS_DIM, dev)?);
        Ok(out)
    }

    pub(super) fn from_tensors(t: &HashMap<String, Tensor>) -> Result<Self, AlgorithmError> {
        let get = |name: &str, len: usize| -> Result<Vec<f64>, AlgorithmError> {
            let v: Vec<f64> = t
                .get(name)
                .ok_or_else(|| AlgorithmError::Missing {
                    group: "optimizer".into(),
                    tensor: format!("{OBS_STATS_PREFIX}{name}"),
                })?
                .flatten_all()?
                .to_dtype(DType::F64)?
                .to_vec1()?;
            if v.len() != len || v.iter().any(|x| !x.is_finite()) {
                return Err(CandleError::Msg(format!(
                    "{OBS_STATS_PREFIX}{name}: {} values, want {len} finite ones",
                    v.len()
                ))
                .into());
            }
            Ok(v)
        };
        let mut s = Self {
            count: get("count", 1)?[0],
            ..Self::default()
        };
        s.mean.copy_from_slice(&get("mean", OBS_DIM)?);
        s.m2.copy_from_slice(&get("m2", OBS_DIM)?);
        Ok(s)
    }
}
