//! How items are picked: uniformly, or in proportion to priority^alpha (a sum tree), with
//! the importance weights of prioritized replay (Schaul et al. 2016, eq. 1 and section 3.4).

pub use alsac_common::rng::Rng;

/// Priorities of every slot in a sum tree and a min tree over `capacity` leaves.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorityTree {
    leaves: usize,
    alpha: f64,
    /// Largest raw priority seen; new items get it.
    max_priority: f64,
    /// `max_priority^alpha`, kept so an insert costs no `powf`.
    max_scaled: f64,
    sum: Vec<f64>,
    min: Vec<f64>,
}

/// Priorities below this are raised to it, so every item keeps a chance.
pub const MIN_PRIORITY: f64 = 1e-6;

impl PriorityTree {
    /// A tree for `capacity` slots with exponent `alpha`.
    pub fn new(capacity: usize, alpha: f64) -> Self {
        let leaves = capacity.next_power_of_two().max(1);
        Self {
            leaves,
            alpha,
            max_priority: 1.0,
            max_scaled: 1.0,
            sum: vec![0.0; 2 * leaves],
            min: vec![f64::INFINITY; 2 * leaves],
        }
    }

    /// Sum of priority^alpha over all slots.
    pub fn total(&self) -> f64 {
        self.sum[1]
    }

    /// Smallest priority^alpha over the filled slots.
    pub fn min(&self) -> f64 {
        self.min[1]
    }

    /// priority^alpha of a slot.
    pub fn get(&self, slot: usize) -> f64 {
        self.sum[self.leaves + slot]
    }

    /// The largest raw priority seen.
    pub fn max_priority(&self) -> f64 {
        self.max_priority
    }

    /// The exponent alpha.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    fn set_scaled(&mut self, slot: usize, value: f64) {
        let mut i = self.leaves + slot;
        self.sum[i] = value;
        self.min[i] = value;
        while i > 1 {
            i /= 2;
            self.sum[i] = self.sum[2 * i] + self.sum[2 * i + 1];
            self.min[i] = self.min[2 * i].min(self.min[2 * i + 1]);
        }
    }

    /// Gives a newly written slot the largest priority seen, so it is sampled soon.
    pub fn on_insert(&mut self, slot: usize) {
        self.set_scaled(slot, self.max_scaled);
    }

    /// Sets a slot's raw priority (non-finite or tiny values are raised to [`MIN_PRIORITY`]).
    pub fn update(&mut self, slot: usize, priority: f64) {
        let p = if priority.is_finite() {
            priority.max(MIN_PRIORITY)
        } else {
            MIN_PRIORITY
        };
        let scaled = p.powf(self.alpha);
        if p > self.max_priority {
            self.max_priority = p;
            self.max_scaled = scaled;
        }
        self.set_scaled(slot, scaled);
    }

    /// The slot whose cumulative interval holds `mass` (0 <= mass < total).
    pub fn find(&self, mut mass: f64) -> usize {
        let mut i = 1;
        while i < self.leaves {
            let left = self.sum[2 * i];
            if mass < left {
                i *= 2;
            } else {
                mass -= left;
                i = 2 * i + 1;
            }
        }
        i - self.leaves
    }

    /// Draws `slots.len()` slots, one from each of as many equal strata of the total mass, and
    /// writes their importance weights `(N P(i))^-beta / max_j (N P(j))^-beta`.
    ///
    /// All items descend the tree together, one level at a time: the loads of different items
    /// are independent, so their cache misses overlap instead of queueing one item after another
    /// (a 2^20-leaf tree does not fit in cache).
    pub fn sample(
        &self,
        rng: &mut Rng,
        n_items: usize,
        beta: f64,
        slots: &mut [usize],
        weights: &mut [f32],
    ) {
        const CHUNK: usize = 64;
        let total = self.total();
        let b = slots.len();
        let segment = total / b as f64;
        let n = n_items as f64;
        let max_weight = (n * self.min() / total).powf(-beta);
        let mut mass = [0.0f64; CHUNK];
        let mut node = [1usize; CHUNK];
        for start in (0..b).step_by(CHUNK) {
            let m = (b - start).min(CHUNK);
            for j in 0..m {
                let i = start + j;
                mass[j] = ((i as f64 + rng.next_f64()) * segment).min(total * (1.0 - 1e-12));
                node[j] = 1;
            }
            let mut width = self.leaves;
            while width > 1 {
                for j in 0..m {
                    let left = self.sum[2 * node[j]];
                    let go_right = mass[j] >= left;
                    mass[j] -= if go_right { left } else { 0.0 };
                    node[j] = 2 * node[j] + usize::from(go_right);
                }
                width /= 2;
            }
            for j in 0..m {
                let mut slot = node[j] - self.leaves;
                // Float rounding can land on an empty leaf at the far end; step back.
                while self.get(slot) == 0.0 && slot > 0 {
                    slot -= 1;
                }
                slots[start + j] = slot;
                let p = self.get(slot) / total;
                weights[start + j] = ((n * p).powf(-beta) / max_weight) as f32;
            }
        }
    }

    /// The scaled leaves and max priority, for snapshots.
    pub(crate) fn leaves_scaled(&self, len: usize) -> (&[f64], f64) {
        (&self.sum[self.leaves..self.leaves + len], self.max_priority)
    }

    /// Rebuilds a tree from snapshot leaves.
    pub(crate) fn from_leaves(
        capacity: usize,
        alpha: f64,
        max_priority: f64,
        scaled: &[f64],
    ) -> Self {
        let mut t = Self::new(capacity, alpha);
        t.max_priority = max_priority;
        t.max_scaled = max_priority.powf(alpha);
        for (slot, v) in scaled.iter().enumerate() {
            t.sum[t.leaves + slot] = *v;
            t.min[t.leaves + slot] = if *v > 0.0 { *v } else { f64::INFINITY };
        }
        for i in (1..t.leaves).rev() {
            t.sum[i] = t.sum[2 * i] + t.sum[2 * i + 1];
            t.min[i] = t.min[2 * i].min(t.min[2 * i + 1]);
        }
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tree_sums_and_finds() {
        let mut t = PriorityTree::new(5, 1.0);
        for (slot, p) in [1.0, 2.0, 3.0, 4.0, 0.5].iter().enumerate() {
            t.update(slot, *p);
        }
        assert_eq!(t.total(), 10.5);
        assert_eq!(t.min(), 0.5);
        assert_eq!(t.find(0.0), 0);
        assert_eq!(t.find(0.99), 0);
        assert_eq!(t.find(1.0), 1);
        assert_eq!(t.find(5.99), 2);
        assert_eq!(t.find(10.2), 4);
    }
}
