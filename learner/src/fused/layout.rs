//! Flat parameter storage: the variables of a candle `VarMap`, sorted by name (the order of
//! `common::nets::adam::Adam`), one after the other in one `Vec<f32>`.

use std::collections::HashMap;

use alsac_common::nets::candle::{Device, Tensor};
use alsac_common::nets::candle_nn::VarMap;

use crate::algorithm::CandleError;

/// A parameter the fused networks need is not where they look for it.
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    /// No variable of that name.
    #[error("the network has no parameter {0:?}")]
    Missing(String),
    /// A variable of another rank.
    #[error("parameter {name:?} has shape {shape:?}, expected rank {rank}")]
    Rank {
        /// Its name.
        name: String,
        /// Its shape.
        shape: Vec<usize>,
        /// The rank expected.
        rank: usize,
    },
    /// A variable of another shape than the kernel needs.
    #[error("parameter {name:?} has shape {got}, expected {want}")]
    Shape {
        /// Its name.
        name: String,
        /// The shape expected.
        want: String,
        /// Its shape.
        got: String,
    },
    /// candle failed while copying.
    #[error(transparent)]
    Candle(#[from] CandleError),
}

/// Names, shapes and offsets of the variables of one `VarMap`.
#[derive(Debug, Clone)]
pub struct Layout {
    names: Vec<String>,
    shapes: Vec<Vec<usize>>,
    offsets: Vec<usize>,
    index: HashMap<String, usize>,
    total: usize,
}

fn lock_err() -> CandleError {
    CandleError::Msg("VarMap lock poisoned".into())
}

impl Layout {
    /// The layout of `map`'s variables.
    pub fn of(map: &VarMap) -> Result<Self, LayoutError> {
        let data = map.data().lock().map_err(|_| lock_err())?;
        let mut names: Vec<String> = data.keys().cloned().collect();
        names.sort();
        let mut shapes = Vec::with_capacity(names.len());
        let mut offsets = Vec::with_capacity(names.len());
        let mut total = 0;
        for name in &names {
            let dims = data[name].as_tensor().dims().to_vec();
            offsets.push(total);
            total += dims.iter().product::<usize>();
            shapes.push(dims);
        }
        let index = names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), i))
            .collect();
        Ok(Self {
            names,
            shapes,
            offsets,
            index,
            total,
        })
    }

    /// Floats in all.
    pub fn len(&self) -> usize {
        self.total
    }

    /// True for a map without variables.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// Whether a variable of that name exists.
    pub fn has(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Offset and shape of `name`, which must have rank `rank`.
    pub fn find(&self, name: &str, rank: usize) -> Result<(usize, &[usize]), LayoutError> {
        let i = *self
            .index
            .get(name)
            .ok_or_else(|| LayoutError::Missing(name.to_string()))?;
        if self.shapes[i].len() != rank {
            return Err(LayoutError::Rank {
                name: name.into(),
                shape: self.shapes[i].clone(),
                rank,
            });
        }
        Ok((self.offsets[i], &self.shapes[i]))
    }

    /// `(name, shape, range)` of every variable, in order.
    pub fn entries(&self) -> impl Iterator<Item = (&str, &[usize], std::ops::Range<usize>)> {
        self.names.iter().enumerate().map(|(i, n)| {
            let len: usize = self.shapes[i].iter().product();
            (
                n.as_str(),
                self.shapes[i].as_slice(),
                self.offsets[i]..self.offsets[i] + len,
            )
        })
    }

    /// The values of `map`'s variables, flat.
    pub fn pull(&self, map: &VarMap) -> Result<Vec<f32>, LayoutError> {
        let data = map.data().lock().map_err(|_| lock_err())?;
        let mut out = Vec::with_capacity(self.total);
        for name in &self.names {
            let var = data
                .get(name)
                .ok_or_else(|| LayoutError::Missing(name.clone()))?;
            out.extend(var.as_tensor().flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Flat values of tensors named as this layout's variables (with `prefix`).
    pub fn pull_tensors(
        &self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
    ) -> Result<Vec<f32>, LayoutError> {
        let mut out = Vec::with_capacity(self.total);
        for name in &self.names {
            let key = format!("{prefix}{name}");
            let t = tensors
                .get(&key)
                .ok_or_else(|| LayoutError::Missing(key.clone()))?;
            out.extend(t.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Writes `flat` into `map`'s variables.
    pub fn push(&self, flat: &[f32], map: &VarMap) -> Result<(), LayoutError> {
        let data = map.data().lock().map_err(|_| lock_err())?;
        for (name, shape, range) in self.entries() {
            let var = data
                .get(name)
                .ok_or_else(|| LayoutError::Missing(name.to_string()))?;
            var.set(&Tensor::from_slice(&flat[range], shape, var.device())?)?;
        }
        Ok(())
    }

    /// `flat` as named tensors (`prefix` + name), copies.
    pub fn tensors(
        &self,
        flat: &[f32],
        prefix: &str,
        out: &mut HashMap<String, Tensor>,
    ) -> Result<(), LayoutError> {
        for (name, shape, range) in self.entries() {
            out.insert(
                format!("{prefix}{name}"),
                Tensor::from_slice(&flat[range], shape, &Device::Cpu)?,
            );
        }
        Ok(())
    }
}
