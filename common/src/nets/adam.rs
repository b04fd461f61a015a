//! Adam (Kingma & Ba 2015) whose whole state (first and second moments, step count) can be
//! saved and restored exactly: candle's own AdamW keeps it private, so a checkpoint could not
//! resume it.

use std::collections::HashMap;

use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;

/// Why an optimiser state could not be restored.
#[derive(Debug, thiserror::Error)]
pub enum AdamStateError {
    /// A tensor the optimiser needs is not in the state.
    #[error("optimiser state has no tensor {name:?}")]
    Missing {
        /// Its name.
        name: String,
    },
    /// A tensor has another shape than the parameter it belongs to.
    #[error("optimiser tensor {name:?} has shape {found:?}, the parameter has {expected:?}")]
    Shape {
        /// Its name.
        name: String,
        /// The shape in the state.
        found: Vec<usize>,
        /// The parameter's shape.
        expected: Vec<usize>,
    },
    /// candle failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Adam over the variables of one `VarMap`, in a fixed order (sorted by name). A clone shares
/// the variables and holds its own moments.
#[derive(Debug, Clone)]
pub struct Adam {
    names: Vec<String>,
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: u64,
    /// Learning rate.
    pub lr: f64,
    /// Exponential decay of the first moment.
    pub beta1: f64,
    /// Exponential decay of the second moment.
    pub beta2: f64,
    /// Added to the denominator.
    pub eps: f64,
}

impl Adam {
    /// Adam with the usual betas (0.9, 0.999) and eps 1e-8 over every variable of `varmap`.
    pub fn new(varmap: &VarMap, lr: f64) -> Result<Self> {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        let mut named: Vec<(String, Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        drop(data);
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let m = named
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let v = named
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let (names, vars) = named.into_iter().unzip();
        Ok(Self {
            names,
            vars,
            m,
            v,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// One update from `grads`; a variable without a gradient is left alone.
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2 = 1.0 - self.beta2.powi(t);
        for i in 0..self.vars.len() {
            let Some(g) = grads.get(self.vars[i].as_tensor()) else {
                continue;
            };
            let m = ((&self.m[i] * self.beta1)? + (g * (1.0 - self.beta1))?)?;
            let v = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let m_hat = (&m / bias1)?;
            let v_hat = (&v / bias2)?;
            let update = (m_hat / (v_hat.sqrt()? + self.eps)?)?;
            let next = (self.vars[i].as_tensor() - (update * self.lr)?)?;
            self.vars[i].set(&next)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// The state as named tensors: `adam.m.<var>`, `adam.v.<var>`, and `adam.step` as the two
    /// u32 halves of the u64 count (a float would lose bits).
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, name) in self.names.iter().enumerate() {
            out.insert(format!("adam.m.{name}"), self.m[i].clone());
            out.insert(format!("adam.v.{name}"), self.v[i].clone());
        }
        let halves = [(self.step >> 32) as u32, self.step as u32];
        out.insert(
            "adam.step".into(),
            Tensor::new(
                &halves,
                self.vars
                    .first()
                    .map_or(&candle_core::Device::Cpu, |v| v.device()),
            )?,
        );
        Ok(out)
    }

    /// Restores a state written by [`Adam::state`], checking every tensor's shape.
    pub fn load_state(
        &mut self,
        state: &HashMap<String, Tensor>,
    ) -> std::result::Result<(), AdamStateError> {
        let get = |name: &str| {
            state.get(name).ok_or_else(|| AdamStateError::Missing {
                name: name.to_string(),
            })
        };
        let mut m = Vec::with_capacity(self.vars.len());
        let mut v = Vec::with_capacity(self.vars.len());
        for (i, name) in self.names.iter().enumerate() {
            let expected = self.vars[i].as_tensor().dims().to_vec();
            for (slot, key) in [
                (&mut m, format!("adam.m.{name}")),
                (&mut v, format!("adam.v.{name}")),
            ] {
                let t = get(&key)?;
                if t.dims() != expected.as_slice() {
                    return Err(AdamStateError::Shape {
                        name: key,
                        found: t.dims().to_vec(),
                        expected,
                    });
                }
                slot.push(t.clone());
            }
        }
        let halves = get("adam.step")?.to_vec1::<u32>()?;
        let [hi, lo] = halves[..] else {
            return Err(AdamStateError::Shape {
                name: "adam.step".into(),
                found: vec![halves.len()],
                expected: vec![2],
            });
        };
        self.m = m;
        self.v = v;
        self.step = ((hi as u64) << 32) | lo as u64;
        Ok(())
    }
}
