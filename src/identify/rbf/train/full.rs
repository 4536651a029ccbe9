//! The full encoding: the paper's (12), every centre, spread, kernel choice and output weight
//! in the whale, judged by (13).

use super::centres::Prepared;
use super::rmse;
use crate::identify::rbf::{Coriolis, Gravity, HiddenLayer, Kernel, RbfModel, RbfParams, tri_len};
use crate::identify::{IdentifyError, SampleSet};
use crate::optim::{Bounds, Objective};

/// Full encoding: fixed counts; per network centres, log spreads, kernel indices, weights.
pub(super) struct FullObjective<'a> {
    pub prep: Prepared<'a>,
    pub counts: [usize; 3],
    pub weight_bound: f64,
    pub batch: SampleSet,
}

impl FullObjective<'_> {
    fn outputs(&self) -> [usize; 3] {
        let n = self.prep.dof;
        [tri_len(n), n * n, n]
    }

    fn dims(&self) -> [usize; 3] {
        [self.prep.dof, 2 * self.prep.dof, self.prep.dof]
    }

    pub fn bounds(&self) -> Result<Bounds, IdentifyError> {
        let (mut lo, mut hi) = (Vec::new(), Vec::new());
        for net in 0..3 {
            let (n, d, o) = (self.counts[net], self.dims()[net], self.outputs()[net]);
            lo.extend(std::iter::repeat_n(-1.2, n * d));
            hi.extend(std::iter::repeat_n(1.2, n * d));
            lo.extend(std::iter::repeat_n(0.05f64.ln(), n));
            hi.extend(std::iter::repeat_n(3.0f64.ln(), n));
            lo.extend(std::iter::repeat_n(0.0, n));
            hi.extend(std::iter::repeat_n(Kernel::ALL.len() as f64 - 1e-9, n));
            lo.extend(std::iter::repeat_n(-self.weight_bound, (n + 1) * o));
            hi.extend(std::iter::repeat_n(self.weight_bound, (n + 1) * o));
        }
        if self.prep.friction {
            let nn = self.prep.dof * self.prep.dof;
            lo.extend(std::iter::repeat_n(-self.weight_bound, nn));
            hi.extend(std::iter::repeat_n(self.weight_bound, nn));
        }
        Bounds::new(lo, hi).map_err(|e| IdentifyError::Numerical(e.to_string()))
    }

    pub fn decode(&self, x: &[f64]) -> Result<RbfModel, IdentifyError> {
        let mut at = 0;
        let mut take = |len: usize| {
            let s = &x[at..at + len];
            at += len;
            s
        };
        let mut layers = Vec::new();
        let mut weights = Vec::new();
        for net in 0..3 {
            let (n, d, o) = (self.counts[net], self.dims()[net], self.outputs()[net]);
            let centres = take(n * d).to_vec();
            let spreads = take(n).iter().map(|v| v.exp()).collect();
            let kernels = take(n)
                .iter()
                .map(|v| Kernel::ALL[(v.floor().max(0.0) as usize).min(Kernel::ALL.len() - 1)])
                .collect();
            layers.push(HiddenLayer {
                dim: d,
                centres,
                spreads,
                kernels,
                input_weights: Vec::new(),
            });
            weights.push(take((n + 1) * o).to_vec());
        }
        let friction = if self.prep.friction {
            take(self.prep.dof * self.prep.dof).to_vec()
        } else {
            Vec::new()
        };
        let mut layers = layers.into_iter();
        let mut weights = weights.into_iter();
        let mut next = || {
            (
                layers.next().unwrap_or_else(empty_layer),
                weights.next().unwrap_or_default(),
            )
        };
        let (m_layer, m_weights) = next();
        let (c_layer, c_weights) = next();
        let (g_layer, g_weights) = next();
        RbfModel::try_from(RbfParams {
            dof: self.prep.dof,
            normalisation: self.prep.norm.clone(),
            m_layer,
            c_layer,
            g_layer,
            m_weights,
            c_weights,
            g_weights,
            friction,
            coriolis: Coriolis::Network,
            gravity: Gravity::Network,
        })
    }

    fn dimension(&self) -> usize {
        let mut total = 0;
        for net in 0..3 {
            let (n, d, o) = (self.counts[net], self.dims()[net], self.outputs()[net]);
            total += n * d + 2 * n + (n + 1) * o;
        }
        if self.prep.friction {
            total += self.prep.dof * self.prep.dof;
        }
        total
    }
}

fn empty_layer() -> HiddenLayer {
    HiddenLayer {
        dim: 1,
        centres: Vec::new(),
        spreads: Vec::new(),
        kernels: Vec::new(),
        input_weights: Vec::new(),
    }
}

impl Objective for FullObjective<'_> {
    fn dim(&self) -> usize {
        self.dimension()
    }

    fn value(&self, x: &[f64]) -> f64 {
        match self.decode(x) {
            Ok(model) => rmse(&model, &self.batch.view()),
            Err(_) => f64::INFINITY,
        }
    }
}
