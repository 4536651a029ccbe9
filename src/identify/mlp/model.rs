//! The fitted network: its document and its predictions.

use super::*;

/// A fitted network as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpParams {
    /// Widths `[3n, hidden.., n]`.
    pub layer_sizes: Vec<usize>,
    /// Activation of the hidden layers.
    pub activation: Activation,
    /// Per layer `l`, the row-major `layer_sizes[l + 1] x layer_sizes[l]` weight matrix.
    pub weights: Vec<Vec<f64>>,
    /// Per layer `l`, `layer_sizes[l + 1]` biases.
    pub biases: Vec<Vec<f64>>,
    /// Training mean of the inputs `[q, qd, qdd]` (`3n`).
    pub input_mean: Vec<f64>,
    /// Training standard deviation of the inputs (`3n`, > 0).
    pub input_std: Vec<f64>,
    /// Training mean of the torques (`n`), N*m.
    pub output_mean: Vec<f64>,
    /// Training standard deviation of the torques (`n`, > 0), N*m.
    pub output_std: Vec<f64>,
}

impl MlpParams {
    pub(super) fn new(
        net: &Net,
        input_mean: Vec<f64>,
        input_std: Vec<f64>,
        output_mean: Vec<f64>,
        output_std: Vec<f64>,
    ) -> Self {
        Self {
            layer_sizes: net.sizes(),
            activation: net.activation,
            weights: net
                .layers
                .iter()
                .map(|l| l.w.transpose().as_slice().to_vec())
                .collect(),
            biases: net.layers.iter().map(|l| l.b.as_slice().to_vec()).collect(),
            input_mean,
            input_std,
            output_mean,
            output_std,
        }
    }
}

/// A trained perceptron, ready to predict torques in N*m.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "MlpParams", into = "MlpParams")]
pub struct MlpModel {
    params: MlpParams,
    net: Net,
}

impl PartialEq for MlpModel {
    fn eq(&self, other: &Self) -> bool {
        self.params == other.params
    }
}

impl From<MlpModel> for MlpParams {
    fn from(m: MlpModel) -> Self {
        m.params
    }
}

impl TryFrom<MlpParams> for MlpModel {
    type Error = IdentifyError;

    fn try_from(params: MlpParams) -> Result<Self, IdentifyError> {
        let invalid = |msg: String| Err(IdentifyError::Invalid(format!("MLP model: {msg}")));
        let sizes = &params.layer_sizes;
        if sizes.len() < 2 {
            return invalid(format!("{} layer sizes, at least 2 needed", sizes.len()));
        }
        if let Some(w) = sizes.iter().find(|w| **w == 0 || **w > MAX_WIDTH) {
            return invalid(format!("layer width {w} is outside 1..={MAX_WIDTH}"));
        }
        let (inputs, n) = (sizes[0], sizes[sizes.len() - 1]);
        if inputs != 3 * n {
            return invalid(format!(
                "{inputs} inputs for {n} outputs, expected {}",
                3 * n
            ));
        }
        let layers = sizes.len() - 1;
        if params.weights.len() != layers || params.biases.len() != layers {
            return invalid(format!(
                "{} weight matrices and {} bias vectors for {layers} layers",
                params.weights.len(),
                params.biases.len()
            ));
        }
        for (l, io) in sizes.windows(2).enumerate() {
            if params.weights[l].len() != io[0] * io[1] || params.biases[l].len() != io[1] {
                return invalid(format!(
                    "layer {l} has {} weights and {} biases, expected {} x {} and {}",
                    params.weights[l].len(),
                    params.biases[l].len(),
                    io[1],
                    io[0],
                    io[1]
                ));
            }
        }
        for (what, v, len) in [
            ("input_mean", &params.input_mean, inputs),
            ("input_std", &params.input_std, inputs),
            ("output_mean", &params.output_mean, n),
            ("output_std", &params.output_std, n),
        ] {
            if v.len() != len {
                return invalid(format!("{what} has {} entries, expected {len}", v.len()));
            }
        }
        let all = params
            .weights
            .iter()
            .chain(&params.biases)
            .chain([&params.input_mean, &params.output_mean])
            .flatten();
        if all.into_iter().any(|v| !v.is_finite()) {
            return invalid("a weight, bias or mean is not finite".into());
        }
        let stds = params.input_std.iter().chain(&params.output_std);
        if stds.into_iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return invalid("a standard deviation is not a positive finite number".into());
        }
        let net = Net {
            layers: sizes
                .windows(2)
                .zip(params.weights.iter().zip(&params.biases))
                .map(|(io, (w, b))| Layer {
                    w: DMatrix::from_row_slice(io[1], io[0], w),
                    b: DVector::from_column_slice(b),
                })
                .collect(),
            activation: params.activation,
        };
        Ok(Self { params, net })
    }
}

impl MlpModel {
    /// The stored parameters.
    pub fn params(&self) -> &MlpParams {
        &self.params
    }

    /// Layer widths `[3n, hidden.., n]`.
    pub fn layer_sizes(&self) -> &[usize] {
        &self.params.layer_sizes
    }

    /// Torques for many states at once, by matrix products.
    ///
    /// `inputs_rows` holds `rows` states row-major, each `[q (n), qd (n), qdd (n)]`; `out`
    /// receives `rows x n` torques row-major, N*m. Errors if the lengths do not match.
    pub fn predict_batch(&self, inputs_rows: &[f64], out: &mut [f64]) -> Result<(), IdentifyError> {
        let n = self.dof();
        let rows = inputs_rows.len() / (3 * n);
        if inputs_rows.len() != rows * 3 * n || out.len() != rows * n {
            return Err(IdentifyError::Invalid(format!(
                "predict_batch: {} inputs and {} outputs do not form rows of {} and {n}",
                inputs_rows.len(),
                out.len(),
                3 * n
            )));
        }
        let p = &self.params;
        for (input, output) in inputs_rows
            .chunks(PREDICT_CHUNK * 3 * n)
            .zip(out.chunks_mut(PREDICT_CHUNK * n))
        {
            let mut x = DMatrix::from_column_slice(3 * n, input.len() / (3 * n), input);
            standardise(&mut x, &p.input_mean, &p.input_std);
            let y = self.net.predict(x);
            for (o, col) in output.chunks_mut(n).zip(y.column_iter()) {
                for j in 0..n {
                    o[j] = col[j] * p.output_std[j] + p.output_mean[j];
                }
            }
        }
        Ok(())
    }
}

impl InverseDynamics for MlpModel {
    fn dof(&self) -> usize {
        self.params.output_mean.len()
    }

    /// A black box: nothing holds its predictions away from the training data.
    fn physical_away_from_data(&self) -> bool {
        false
    }

    fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], tau: &mut [f64]) {
        let n = self.dof();
        let p = &self.params;
        let mut a = [0.0; MAX_WIDTH];
        let mut z = [0.0; MAX_WIDTH];
        let state = q[..n].iter().chain(&qd[..n]).chain(&qdd[..n]);
        let scaling = p.input_mean.iter().zip(&p.input_std);
        for ((v, x), (mean, std)) in a.iter_mut().zip(state).zip(scaling) {
            *v = (x - mean) / std;
        }
        let last = self.net.layers.len() - 1;
        for (l, layer) in self.net.layers.iter().enumerate() {
            let (out, width) = layer.w.shape();
            let zs = &mut z[..out];
            zs.copy_from_slice(layer.b.as_slice());
            // Column-major weights: accumulate input-weighted columns.
            for (col, x) in layer.w.as_slice().chunks_exact(out).zip(&a[..width]) {
                for (zo, w) in zs.iter_mut().zip(col) {
                    *zo += w * x;
                }
            }
            if l < last {
                for v in zs.iter_mut() {
                    *v = self.net.activation.apply(*v);
                }
            }
            std::mem::swap(&mut a, &mut z);
        }
        for j in 0..n {
            tau[j] = a[j] * p.output_std[j] + p.output_mean[j];
        }
    }
}
