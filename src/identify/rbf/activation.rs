//! The hidden layers on blocks of states: activations, their slopes, input gradients and time
//! derivatives. Used by the model's evaluation ([`super::eval`]) and by the least-squares
//! design matrix ([`super::fit`]), so both see the same activations.
//!
//! A block holds `ld` states column by column (state index fastest, `ld` a multiple of
//! [`PAD`](super::gemm::PAD)); column `d` of an input block is input `d` of every state.
//! Squared distances come from one matrix product, `|x'|^2 + |c'|^2 - 2 x' c'^T` (primes:
//! scaled by the input weights): on inputs normalised to about [-1, 1] this loses at most a few
//! 1e-15 absolutely to cancellation in double precision (about 1e-6 in single; clamped at
//! zero), far below any model's error and the same for every state. The layers are written
//! once for both precisions ([`Real`]); their constants are built in double precision and
//! rounded ([`LayerPrep::cast`]). The kernel is fixed per neuron, so the element-wise loops run over all
//! states of a column and vectorise ([`fastmath`] is branch-free).

use super::fastmath;
use super::gemm::{Isa, Real, gemm};
use super::model::{HiddenLayer, Kernel};

/// The product kernels and the rows of a block: every product of a block goes through it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Ctx<const WIDE: bool, const FMA: bool> {
    pub isa: Isa<WIDE, FMA>,
    /// Rows per column (the states, padded).
    pub ld: usize,
}

impl<const WIDE: bool, const FMA: bool> Ctx<WIDE, FMA> {
    /// `c = a b` for `a` of `k` columns and `b` a `k x m` row-major constant.
    #[inline(always)]
    pub fn gemm<T: Real>(self, c: &mut [T], a: &[T], b: &[T], k: usize, m: usize) {
        gemm(self.isa, c, a, b, self.ld, k, m);
    }
}

/// `offset_d + scale * (...)`: how [`LayerPrep::contract_gradients`] lands in its output.
#[derive(Debug, Clone, Copy)]
pub(super) struct Affine<'a, T> {
    pub scale: T,
    pub offset: &'a [T],
}

/// Constants of one hidden layer for blocks of states, computed when a model (or a structure
/// to fit) is built.
///
/// With weights per neuron ([`HiddenLayer::per_neuron_weights`]) the layer is evaluated in
/// [`Run`]s of consecutive neurons sharing one weight vector (the chain form's groups), each
/// over the inputs of nonzero weight only.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct LayerPrep<T = f64> {
    pub dim: usize,
    pub neurons: usize,
    /// `1 / sigma_j^2`.
    inv_s2: Vec<T>,
    kernels: Vec<Kernel>,
    /// The layer's input weights (ones if it has none; unused with weights per neuron).
    w: Vec<T>,
    /// `wh_d = w_d^2 / half_d`: the activation gradient with respect to `q_d` is
    /// `grad_jd = f_j wh_d (x_d - c_jd)` (`f_j = 2 psi_j' / sigma_j^2`, the chain rule
    /// through the input weights and the normalisation).
    wh: Vec<T>,
    /// `-2 w_d c_jd` (weighted centres), `dim x neurons` row-major: the right factor of the
    /// distance product.
    cw_t: Vec<T>,
    /// `|c'_j|^2`.
    cn: Vec<T>,
    /// The centres, `neurons x dim` and `dim x neurons` row-major.
    centres: Vec<T>,
    centres_t: Vec<T>,
    /// `w_jd^2 / half_d` of every neuron, `neurons x dim` row-major.
    grad_scale: Vec<T>,
    /// Per neuron: the runs (empty otherwise).
    runs: Vec<Run<T>>,
}

/// Neurons `j0..j1` of a layer with weights per neuron that share one weight vector.
#[derive(Debug, Clone, PartialEq)]
struct Run<T = f64> {
    j0: usize,
    j1: usize,
    /// The inputs of nonzero weight, their weights and `w_d^2 / half_d`.
    dims: Vec<usize>,
    w: Vec<T>,
    wh: Vec<T>,
    /// `-2 w_d c_jd` over `dims`, `k x len` row-major, and `|c'_j|^2`.
    cw_t: Vec<T>,
    cn: Vec<T>,
    /// The centres over `dims`, `len x k` and `k x len` row-major.
    c: Vec<T>,
    c_t: Vec<T>,
}

/// `f a^T` of a row-major `rows x cols` matrix, row-major `cols x rows`.
pub(super) fn transpose(a: &[f64], rows: usize, cols: usize, f: f64) -> Vec<f64> {
    (0..cols)
        .flat_map(|c| (0..rows).map(move |r| f * a[r * cols + c]))
        .collect()
}

/// `half_d` of input `d`: the position inputs' half ranges (inputs beyond them, the velocity
/// half of the C layer's, are never differentiated).
fn half_of(half: &[f64], d: usize) -> f64 {
    half.get(d).copied().unwrap_or(1.0)
}

impl Run {
    fn new(h: &HiddenLayer, half: &[f64], j0: usize, j1: usize) -> Self {
        let dim = h.dim;
        let weights = &h.input_weights[j0 * dim..(j0 + 1) * dim];
        let dims: Vec<usize> = (0..dim).filter(|&d| weights[d] != 0.0).collect();
        let w: Vec<f64> = dims.iter().map(|&d| weights[d]).collect();
        let wh = dims
            .iter()
            .zip(&w)
            .map(|(&d, w)| w * w / half_of(half, d))
            .collect();
        let (len, k) = (j1 - j0, dims.len());
        let c: Vec<f64> = (j0..j1)
            .flat_map(|j| dims.iter().map(move |&d| h.centres[j * dim + d]))
            .collect();
        let cw: Vec<f64> = c
            .iter()
            .enumerate()
            .map(|(i, c)| w[i % k.max(1)] * c)
            .collect();
        let cn = (0..len)
            .map(|j| cw[j * k..(j + 1) * k].iter().map(|v| v * v).sum())
            .collect();
        Self {
            j0,
            j1,
            cw_t: transpose(&cw, len, k, -2.0),
            cn,
            c_t: transpose(&c, len, k, 1.0),
            c,
            dims,
            w,
            wh,
        }
    }
}

impl LayerPrep {
    /// The constants of layer `h` whose position inputs have the half ranges `half`.
    pub fn new(h: &HiddenLayer, half: &[f64]) -> Self {
        let (dim, nn) = (h.dim, h.neurons());
        let w: Vec<f64> = (0..dim)
            .map(|d| h.input_weights.get(d).copied().unwrap_or(1.0))
            .collect();
        let wh = (0..dim).map(|d| w[d] * w[d] / half_of(half, d)).collect();
        let grad_scale = (0..nn * dim)
            .map(|k| {
                let (j, d) = (k / dim, k % dim);
                let wd = h.weights_of(j).map_or(1.0, |w| w[d]);
                wd * wd / half_of(half, d)
            })
            .collect();
        let mut prep = Self {
            dim,
            neurons: nn,
            inv_s2: h.spreads.iter().map(|s| 1.0 / (s * s)).collect(),
            kernels: h.kernels.clone(),
            wh,
            cw_t: Vec::new(),
            cn: Vec::new(),
            centres: h.centres.clone(),
            centres_t: transpose(&h.centres, nn, dim, 1.0),
            grad_scale,
            runs: Vec::new(),
            w,
        };
        if h.per_neuron_weights() {
            let same = |a: usize, b: usize| {
                h.input_weights[a * dim..(a + 1) * dim] == h.input_weights[b * dim..(b + 1) * dim]
            };
            let mut j0 = 0;
            for j in 1..=nn {
                if j == nn || !same(j0, j) {
                    prep.runs.push(Run::new(h, half, j0, j));
                    j0 = j;
                }
            }
            return prep;
        }
        let cw: Vec<f64> = h
            .centres
            .iter()
            .enumerate()
            .map(|(k, c)| prep.w[k % dim] * c)
            .collect();
        prep.cn = cw
            .chunks_exact(dim)
            .map(|c| c.iter().map(|v| v * v).sum())
            .collect();
        prep.cw_t = transpose(&cw, nn, dim, -2.0);
        prep
    }

    /// The same constants rounded to the precision `U`.
    pub fn cast<U: Real>(&self) -> LayerPrep<U> {
        let c = |v: &[f64]| v.iter().map(|&x| U::of(x)).collect::<Vec<U>>();
        LayerPrep {
            dim: self.dim,
            neurons: self.neurons,
            inv_s2: c(&self.inv_s2),
            kernels: self.kernels.clone(),
            w: c(&self.w),
            wh: c(&self.wh),
            cw_t: c(&self.cw_t),
            cn: c(&self.cn),
            centres: c(&self.centres),
            centres_t: c(&self.centres_t),
            grad_scale: c(&self.grad_scale),
            runs: self
                .runs
                .iter()
                .map(|r| Run {
                    j0: r.j0,
                    j1: r.j1,
                    dims: r.dims.clone(),
                    w: c(&r.w),
                    wh: c(&r.wh),
                    cw_t: c(&r.cw_t),
                    cn: c(&r.cn),
                    c: c(&r.c),
                    c_t: c(&r.c_t),
                })
                .collect(),
        }
    }

    /// Neuron `j`'s gradient with respect to the positions, `grad_jd = f_j (w_jd^2 / half_d)
    /// (x_d - c_jd)`, into `out[..dim]`, for its slope factor `f` and inputs `x(d)`.
    #[inline]
    pub fn gradient(&self, j: usize, f: f64, x: impl Fn(usize) -> f64, out: &mut [f64]) {
        let dim = self.dim;
        let (scale, c) = (
            &self.grad_scale[j * dim..(j + 1) * dim],
            &self.centres[j * dim..(j + 1) * dim],
        );
        for d in 0..dim {
            out[d] = f * scale[d] * (x(d) - c[d]);
        }
    }
}

impl<T: Real> LayerPrep<T> {
    fn per_neuron(&self) -> bool {
        !self.runs.is_empty()
    }

    /// Activations for the inputs in `x` (`dim` columns): column 0 of `act` is the bias
    /// (ones), column `1 + j` neuron j. With `slope`, its column j receives
    /// `f_j = 2 psi_j'(r) / sigma_j^2` (`r` the scaled squared distance), the factor of the
    /// input gradient. `xw` is working space for `dim + 1` columns.
    #[inline(always)]
    pub fn activations<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        x: &[T],
        act: &mut [T],
        xw: &mut [T],
        mut slope: Option<&mut [T]>,
    ) {
        let (dim, nn, ld) = (self.dim, self.neurons, ctx.ld);
        let xw = &mut xw[..(dim + 1) * ld];
        let (xw, xn) = xw.split_at_mut(dim * ld);
        act[..ld].fill(T::ONE);
        if self.per_neuron() {
            for run in &self.runs {
                let k = run.dims.len();
                xn.fill(T::ZERO);
                for (i, (&d, &w)) in run.dims.iter().zip(&run.w).enumerate() {
                    for ((o, n), &xv) in xw[i * ld..(i + 1) * ld]
                        .iter_mut()
                        .zip(xn.iter_mut())
                        .zip(&x[d * ld..(d + 1) * ld])
                    {
                        *o = w * xv;
                        *n += *o * *o;
                    }
                }
                let cols = &mut act[(1 + run.j0) * ld..(1 + run.j1) * ld];
                if k > 0 {
                    ctx.gemm(cols, &xw[..k * ld], &run.cw_t, k, run.j1 - run.j0);
                } else {
                    cols.fill(T::ZERO);
                }
                self.finish(ctx, run.j0, &run.cn, act, xn, slope.as_deref_mut());
            }
            return;
        }
        xn.fill(T::ZERO);
        for (d, &w) in self.w.iter().enumerate() {
            for ((o, n), &xv) in xw[d * ld..(d + 1) * ld]
                .iter_mut()
                .zip(xn.iter_mut())
                .zip(&x[d * ld..(d + 1) * ld])
            {
                *o = w * xv;
                *n += *o * *o;
            }
        }
        ctx.gemm(&mut act[ld..(nn + 1) * ld], xw, &self.cw_t, dim, nn);
        self.finish(ctx, 0, &self.cn, act, xn, slope);
    }

    /// Turns the distance products of neurons `j0 .. j0 + cn.len()` (columns `1 + j` of `act`)
    /// into activations, and their slopes' gradient factors into `slope` if given.
    ///
    /// In single precision the Gaussians (most neurons of a trained model) have their own
    /// vector kernels ([`Real::gaussians`]); the other kernels are evaluated in double
    /// precision and rounded.
    #[inline(always)]
    fn finish<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        j0: usize,
        cn: &[T],
        act: &mut [T],
        xn: &[T],
        mut slope: Option<&mut [T]>,
    ) {
        let ld = ctx.ld;
        for (j, &cn) in (j0..).zip(cn) {
            let col = &mut act[(1 + j) * ld..(2 + j) * ld];
            let inv = self.inv_s2[j];
            let kernel = self.kernels[j];
            if T::SINGLE && kernel == Kernel::Gaussian {
                T::gaussians(ctx.isa, col, xn, cn, inv);
                // psi' = -psi / 2, so 2 psi' / sigma^2 = -psi inv.
                if let Some(slope) = slope.as_deref_mut() {
                    let minus = T::ZERO - inv;
                    for (f, &a) in slope[j * ld..(j + 1) * ld].iter_mut().zip(col.iter()) {
                        *f = minus * a;
                    }
                }
                continue;
            }
            for (o, &n) in col.iter_mut().zip(xn.iter()) {
                *o = (*o + n + cn).max(T::ZERO) * inv;
            }
            match slope.as_deref_mut() {
                None => match kernel {
                    Kernel::Gaussian => col
                        .iter_mut()
                        .for_each(|o| *o = T::of(fastmath::exp(-0.5 * o.f64()))),
                    Kernel::InverseMultiquadric => col
                        .iter_mut()
                        .for_each(|o| *o = T::of(fastmath::inv_sqrt(1.0 + o.f64()))),
                    Kernel::InverseQuadratic => col
                        .iter_mut()
                        .for_each(|o| *o = T::of(1.0 / (1.0 + o.f64()))),
                },
                Some(slope) => {
                    let f = &mut slope[j * ld..(j + 1) * ld];
                    let two = T::of(2.0) * inv;
                    // One loop per kernel, so that each vectorises on its own.
                    macro_rules! with_slope {
                        ($k:expr) => {
                            for (o, fo) in col.iter_mut().zip(f.iter_mut()) {
                                let (a, sl) = $k.eval_with_slope(o.f64());
                                *o = T::of(a);
                                *fo = two * T::of(sl);
                            }
                        };
                    }
                    match kernel {
                        Kernel::Gaussian => with_slope!(Kernel::Gaussian),
                        Kernel::InverseMultiquadric => with_slope!(Kernel::InverseMultiquadric),
                        Kernel::InverseQuadratic => with_slope!(Kernel::InverseQuadratic),
                    }
                }
            }
        }
    }

    /// `dst_d = offset_d + scale sum_j k_j grad_jd` for `g_j = k_j f_j` (column j of `g`), as
    /// `offset_d + scale wh_d (x_d sg - (g C)_d)` with `sg = sum_j g_j`: one product with the
    /// layer's centres instead of every gradient. With weights per neuron the same run by run
    /// over each run's inputs. `tmp`: working space for `dim + 1` columns.
    #[inline(always)]
    pub fn contract_gradients<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        x: &[T],
        g: &[T],
        to: Affine<'_, T>,
        dst: &mut [T],
        tmp: &mut [T],
    ) {
        let (n, ld) = (self.dim, ctx.ld);
        let column_sum = |cols: &[T], sum: &mut [T]| {
            sum.fill(T::ZERO);
            for col in cols.chunks_exact(ld) {
                for (s, &v) in sum.iter_mut().zip(col) {
                    *s += v;
                }
            }
        };
        if self.per_neuron() {
            for d in 0..n {
                dst[d * ld..(d + 1) * ld].fill(to.offset[d]);
            }
            for run in &self.runs {
                let (k, len) = (run.dims.len(), run.j1 - run.j0);
                if k == 0 {
                    continue;
                }
                let gr = &g[run.j0 * ld..run.j1 * ld];
                let (t, sgr) = tmp[..(k + 1) * ld].split_at_mut(k * ld);
                column_sum(gr, sgr);
                ctx.gemm(t, gr, &run.c, len, k);
                for (i, (&d, &wh)) in run.dims.iter().zip(&run.wh).enumerate() {
                    let f = to.scale * wh;
                    let x = &x[d * ld..(d + 1) * ld];
                    for (((o, &x), &s), &tv) in dst[d * ld..(d + 1) * ld]
                        .iter_mut()
                        .zip(x)
                        .zip(sgr.iter())
                        .zip(&t[i * ld..(i + 1) * ld])
                    {
                        *o += f * (x * s - tv);
                    }
                }
            }
            return;
        }
        let sg = &mut tmp[..ld];
        column_sum(&g[..self.neurons * ld], sg);
        ctx.gemm(dst, g, &self.centres, self.neurons, n);
        for d in 0..n {
            let (f, o0) = (to.scale * self.wh[d], to.offset[d]);
            let x = &x[d * ld..(d + 1) * ld];
            for ((o, &x), &sg) in dst[d * ld..(d + 1) * ld].iter_mut().zip(x).zip(sg.iter()) {
                *o = o0 + f * (x * sg - *o);
            }
        }
    }

    /// `d a_j / dt = grad_j . qd` into columns `1 + j` of `adot` (column 0, the bias's, is
    /// zero), from the slope factors `f` of [`activations`](Self::activations): with
    /// `V_d = wh_d qd_d`, `adot_j = f_j (V . x - (V C^T)_j)`. `tmp`: `dim + 1` columns.
    #[inline(always)]
    pub fn time_derivatives<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        x: &[T],
        qd: &[T],
        f: &[T],
        adot: &mut [T],
        tmp: &mut [T],
    ) {
        let ld = ctx.ld;
        adot[..ld].fill(T::ZERO);
        // `V` over the inputs `dims` (weights `wh`) into `v`, `V . x` into `u`.
        let load = |dims: &mut dyn Iterator<Item = (usize, T)>, v: &mut [T], u: &mut [T]| {
            u.fill(T::ZERO);
            for (i, (d, wh)) in dims.enumerate() {
                let vd = &mut v[i * ld..(i + 1) * ld];
                for (((vd, u), &qd), &x) in vd
                    .iter_mut()
                    .zip(u.iter_mut())
                    .zip(&qd[d * ld..(d + 1) * ld])
                    .zip(&x[d * ld..(d + 1) * ld])
                {
                    *vd = wh * qd;
                    *u += *vd * x;
                }
            }
        };
        let finish = |j0: usize, cols: &mut [T], u: &[T]| {
            for (jj, cj) in cols.chunks_exact_mut(ld).enumerate() {
                let f = &f[(j0 + jj) * ld..(j0 + jj + 1) * ld];
                for ((a, &f), &u) in cj.iter_mut().zip(f).zip(u) {
                    *a = f * (u - *a);
                }
            }
        };
        if self.per_neuron() {
            for run in &self.runs {
                let (k, len) = (run.dims.len(), run.j1 - run.j0);
                let cols = &mut adot[(1 + run.j0) * ld..(1 + run.j1) * ld];
                if k == 0 {
                    cols.fill(T::ZERO);
                    continue;
                }
                let (v, u) = tmp[..(k + 1) * ld].split_at_mut(k * ld);
                load(
                    &mut run.dims.iter().copied().zip(run.wh.iter().copied()),
                    v,
                    u,
                );
                ctx.gemm(cols, v, &run.c_t, k, len);
                finish(run.j0, cols, u);
            }
            return;
        }
        let (n, nn) = (self.dim, self.neurons);
        let (v, u) = tmp[..(n + 1) * ld].split_at_mut(n * ld);
        load(&mut self.wh.iter().copied().enumerate(), v, u);
        let cols = &mut adot[ld..(nn + 1) * ld];
        ctx.gemm(cols, v, &self.centres_t, n, nn);
        finish(0, cols, u);
    }
}
