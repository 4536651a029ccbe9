//! The evaluation of (8): one path for every caller, many states through the three networks
//! as dense products.
//!
//! The planner evaluates whole populations (every whale at every quadrature node), so the model
//! is evaluated on blocks of up to [`CHUNK`] states at once; a single state
//! ([`InverseDynamics::inverse_dynamics`](crate::dynamics::InverseDynamics)) is the block of
//! one, and [`RbfModel::mass_matrix`] runs the first steps on it. Per block of `S` states
//! stored column by column (state index fastest, `S` padded to a multiple of 8 rows), in the
//! order `Eval::torques` takes them:
//!
//! 1. `Eval::load`: inputs normalised into `S x n` (`x_q`) and `S x 2n` (`[x_q, x_v]`) blocks,
//!    the velocities and accelerations copied beside them;
//! 2. `Eval::gravity`: `G^ = A_G W_G`, or for the potential form the contraction of the G
//!    layer's gradients with its weights, straight into the output;
//! 3. `Eval::mass`: the M layer's activations (with `2 psi'(r) / sigma^2` beside them for the
//!    Christoffel form) and the triangle of `M^ = A_M W_M`;
//! 4. `Eval::christoffel` (that form only): `kappa = rho W_M^T` (`rho_p = qd_a qd_b` over the
//!    triangle), whose contraction with the activation gradients gives
//!    `-1/2 d(qd^T M^ qd)/dq`, and `dM^/dt = Adot_M W_M`, with their torques;
//! 5. `Eval::inertia`: `M^ qdd`;
//! 6. `Eval::velocity`: `C^ qd = (A_C W_C) qd` (a residual in the Christoffel form) and the
//!    friction extension.
//!
//! The layers' work is in `activation`, the products in `gemm` (register tiles
//! over weights transposed once when the model is built, AVX-512 or AVX2 when present). A
//! state's torque depends on that state alone, not on its block, so a batch of one block that
//! would run on one core (a line search's single candidate) is split in two parts for two
//! threads (`split_point`), each with its own part of `scratch`. No allocation once
//! `scratch` has grown to one block's size.
//!
//! A batch whose rows repeat its first row's positions and accelerations with other
//! velocities (a gradient's velocity differences, [`VelocityRows`]) runs steps 1 to 3, which
//! read the positions alone, once on the first row's states, copies what steps 4 to 6 read of
//! them into a block of every row's states, and runs steps 4 to 6 on that block
//! (`RowsTorques`): the same arithmetic per state, so the same torques to the bit.

use std::cell::RefCell;

use super::activation::{Affine, Ctx, LayerPrep, transpose};
use super::gemm::{Isa, Kernels, PAD, Vectorised, dispatch};
use super::model::{Accuracy, Coriolis, Gravity, MAX_DOF, RbfModel, RbfParams, tri_len};
use crate::dynamics::{StateBatch, VelocityRows, sign};

/// States per block: large enough for efficient products, small enough that a block's
/// working set (about 4 KiB per state for the reference model) stays in the L2 cache.
pub const CHUNK: usize = 128;

thread_local! {
    /// Working memory of the scalar entry points (one state, one block).
    static SCRATCH: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` with this thread's scratch buffer (a fresh one if it is in use or gone), so that
/// repeated single-state calls do not allocate.
pub(super) fn with_scratch<R>(f: impl FnOnce(&mut Vec<f64>) -> R) -> R {
    let mut buf = SCRATCH
        .try_with(|c| c.try_borrow_mut().map(|mut v| std::mem::take(&mut *v)).ok())
        .ok()
        .flatten()
        .unwrap_or_default();
    let out = f(&mut buf);
    let _ = SCRATCH.try_with(|c| {
        if let Ok(mut v) = c.try_borrow_mut() {
            *v = buf;
        }
    });
    out
}

/// The block structure of sparse M-weights (such as [`Mass::Chain`](super::Mass::Chain)'s): entries whose
/// weights are nonzero only from some neuron on, and neurons that serve only a prefix of the
/// entries, so that `M^ = A W` and `kappa = rho W^T` skip the exact zeros (the products are
/// the same, as a skipped term is `0 * a` of a finite activation).
#[derive(Debug, Clone, PartialEq)]
pub(super) struct SparseM {
    /// `(e0, e1, s, W[s.., e0..e1] row-major)`: entries `e0..e1` use activation columns
    /// `s ..` (`s >= 1`) besides the bias.
    up: Vec<(usize, usize, usize, Vec<f64>)>,
    /// `W[0, ..]`, the bias row.
    bias: Vec<f64>,
    /// `(j0, j1, end, W[j0..j1, ..end]^T row-major)`: neurons `j0..j1` (activation columns,
    /// `>= 1`) serve entries `..end` only.
    kappa: Vec<(usize, usize, usize, Vec<f64>)>,
}

impl SparseM {
    /// The blocks of `w` (`(nm + 1) x t` row-major), or `None` if skipping would save little
    /// (under a fifth of the products).
    fn new(w: &[f64], nm: usize, t: usize) -> Option<Self> {
        let at = |j: usize, p: usize| w[j * t + p];
        let start: Vec<usize> = (0..t)
            .map(|p| (1..=nm).find(|&j| at(j, p) != 0.0).unwrap_or(nm + 1))
            .collect();
        let end: Vec<usize> = (1..=nm)
            .map(|j| (0..t).rev().find(|&p| at(j, p) != 0.0).map_or(0, |p| p + 1))
            .collect();
        let used: usize = start.iter().map(|s| nm + 1 - s).sum();
        if 5 * used > 4 * nm * t {
            return None;
        }
        let runs = |keys: &[usize]| {
            let mut out = Vec::new();
            let mut a = 0;
            for b in 1..=keys.len() {
                if b == keys.len() || keys[b] != keys[a] {
                    out.push((a, b, keys[a]));
                    a = b;
                }
            }
            out
        };
        let up = runs(&start)
            .into_iter()
            .map(|(e0, e1, s)| {
                let block = (s..=nm)
                    .flat_map(|j| (e0..e1).map(move |p| at(j, p)))
                    .collect();
                (e0, e1, s, block)
            })
            .collect();
        let kappa = runs(&end)
            .into_iter()
            .map(|(a, b, e)| {
                let (j0, j1) = (a + 1, b + 1);
                let block = (0..e)
                    .flat_map(|p| (j0..j1).map(move |j| at(j, p)))
                    .collect();
                (j0, j1, e, block)
            })
            .collect();
        Some(Self {
            up,
            bias: w[..t].to_vec(),
            kappa,
        })
    }

    /// `up = act W` (`act`: `ld x (nm + 1)`, column 0 the bias' ones, or zeros for `dM/dt`
    /// when `with_bias` is false).
    #[inline(always)]
    fn apply<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        up: &mut [f64],
        act: &[f64],
        nm: usize,
        with_bias: bool,
    ) {
        let ld = ctx.ld;
        for (e0, e1, s, block) in &self.up {
            let dst = &mut up[e0 * ld..e1 * ld];
            if *s <= nm {
                ctx.gemm(dst, &act[s * ld..(nm + 1) * ld], block, nm + 1 - s, e1 - e0);
            } else {
                dst.fill(0.0);
            }
            if with_bias {
                for (e, col) in (*e0..*e1).zip(dst.chunks_exact_mut(ld)) {
                    let b = self.bias[e];
                    col.iter_mut().for_each(|v| *v += b);
                }
            }
        }
    }

    /// `kappa_j = sum_p W_(1 + j) p rho_p` (`kappa`: `ld x nm`, `rho`: `ld x t`).
    #[inline(always)]
    fn kappa<const WIDE: bool, const FMA: bool>(
        &self,
        ctx: Ctx<WIDE, FMA>,
        kappa: &mut [f64],
        rho: &[f64],
    ) {
        let ld = ctx.ld;
        for (j0, j1, e, block) in &self.kappa {
            let dst = &mut kappa[(j0 - 1) * ld..(j1 - 1) * ld];
            if *e > 0 {
                ctx.gemm(dst, &rho[..e * ld], block, *e, j1 - j0);
            } else {
                dst.fill(0.0);
            }
        }
    }
}

/// Per-model constants of the evaluation, computed when the model is built.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Prepared {
    pub m: LayerPrep,
    pub c: LayerPrep,
    pub g: LayerPrep,
    /// The M^ network's neuron weights transposed, `tri x neurons` row-major: `kappa = rho W`.
    m_weights_t: Vec<f64>,
    /// The M-weights' blocks if they are sparse enough to pay.
    pub m_sparse: Option<SparseM>,
}

impl Prepared {
    pub fn new(p: &RbfParams) -> Self {
        let t = tri_len(p.dof);
        let nm = p.m_layer.neurons();
        let half = &p.normalisation.q_half_range;
        Self {
            m: LayerPrep::new(&p.m_layer, half),
            c: LayerPrep::new(&p.c_layer, half),
            g: LayerPrep::new(&p.g_layer, half),
            m_weights_t: transpose(&p.m_weights[t..], nm, t, 1.0),
            m_sparse: SparseM::new(&p.m_weights, nm, t),
        }
    }
}

/// Splits `buf` into consecutive pieces of the given lengths.
fn carve<const K: usize>(mut buf: &mut [f64], lens: [usize; K]) -> [&mut [f64]; K] {
    lens.map(|len| {
        let (head, tail) = std::mem::take(&mut buf).split_at_mut(len);
        buf = tail;
        head
    })
}

/// Arrays of a block.
const ARRAYS: usize = 19;

/// One block's arrays, `ld` rows per column (column-major, states fastest), carved from the
/// scratch in this order ([`Block::lens`]). Padding rows hold zeros on input and never reach
/// a real row.
struct Block<'s> {
    ld: usize,
    /// Real states.
    s: usize,
    /// `x_q` (`n` columns), `[x_q, x_v]` (`2n`), `qd` and `qdd` (`n` each).
    xq: &'s mut [f64],
    xc: &'s mut [f64],
    qd: &'s mut [f64],
    qdd: &'s mut [f64],
    /// The layers' weighted inputs (`2n + 1`).
    xw: &'s mut [f64],
    /// G: activations (`nG + 1`) and, for the potential, slopes (`nG`).
    act_g: &'s mut [f64],
    slope_g: &'s mut [f64],
    /// M: activations (`nM + 1`), slopes (`nM`), their time derivatives (`nM + 1`) and
    /// `kappa` (`nM`).
    act_m: &'s mut [f64],
    slope_m: &'s mut [f64],
    adot: &'s mut [f64],
    kappa: &'s mut [f64],
    /// Triangles (`n(n+1)/2` each): `rho`, `M^`, `dM^/dt`.
    rho: &'s mut [f64],
    up: &'s mut [f64],
    updot: &'s mut [f64],
    /// C: activations (`nC + 1`) and `C^` (`n^2`).
    act_c: &'s mut [f64],
    cm: &'s mut [f64],
    /// Working space of the gradient contractions (`2n + 2`).
    tmp: &'s mut [f64],
    /// `-1/2 d(qd^T M^ qd)/dq` (`n`), and the torques (`n`).
    extra: &'s mut [f64],
    out: &'s mut [f64],
}

impl<'s> Block<'s> {
    /// Columns per state of each array, in carving order.
    fn lens(p: &RbfParams) -> [usize; ARRAYS] {
        let n = p.dof;
        let t = tri_len(n);
        let (nm, nc, ng) = (
            p.m_layer.neurons(),
            p.c_layer.neurons(),
            p.g_layer.neurons(),
        );
        let christoffel = p.coriolis == Coriolis::Christoffel;
        let (nm_c, t_c) = if christoffel { (nm, t) } else { (0, 0) };
        [
            n,
            2 * n,
            n,
            n,
            2 * n + 1,
            ng + 1,
            match p.gravity {
                Gravity::Network => 0,
                Gravity::Potential => ng,
            },
            nm + 1,
            nm_c,
            nm_c + 1,
            nm_c,
            t_c,
            t,
            t_c,
            nc + 1,
            n * n,
            2 * n + 2,
            n,
            n,
        ]
    }

    /// Values of scratch a block of up to `states` states needs.
    fn scratch_len(p: &RbfParams, states: usize) -> usize {
        Self::lens(p).iter().sum::<usize>() * states.next_multiple_of(PAD)
    }

    fn carve(scratch: &'s mut [f64], p: &RbfParams, s: usize) -> Self {
        let ld = s.next_multiple_of(PAD);
        let lens = Self::lens(p).map(|k| k * ld);
        let total: usize = lens.iter().sum();
        let [
            xq,
            xc,
            qd,
            qdd,
            xw,
            act_g,
            slope_g,
            act_m,
            slope_m,
            adot,
            kappa,
            rho,
            up,
            updot,
            act_c,
            cm,
            tmp,
            extra,
            out,
        ] = carve(&mut scratch[..total], lens);
        Self {
            ld,
            s,
            xq,
            xc,
            qd,
            qdd,
            xw,
            act_g,
            slope_g,
            act_m,
            slope_m,
            adot,
            kappa,
            rho,
            up,
            updot,
            act_c,
            cm,
            tmp,
            extra,
            out,
        }
    }

    /// Column `i` of `a`, real rows only.
    fn col(&self, a: &'s [f64], i: usize) -> &'s [f64] {
        &a[i * self.ld..i * self.ld + self.s]
    }
}

/// The steps of one block for one model on the kernels of `WIDE` and `FMA`.
struct Eval<'m, const WIDE: bool, const FMA: bool> {
    ctx: Ctx<WIDE, FMA>,
    model: &'m RbfModel,
}

impl<const WIDE: bool, const FMA: bool> Eval<'_, WIDE, FMA> {
    /// The torques of the block: every step in order.
    #[inline(always)]
    fn torques(&self, b: &mut Block<'_>) {
        self.gravity(b);
        self.mass(b);
        self.motion(b);
    }

    /// Steps 4 to 6, the ones that read the velocities and accelerations (steps 2 and 3 read
    /// the positions alone).
    #[inline(always)]
    fn motion(&self, b: &mut Block<'_>) {
        if self.model.p.coriolis == Coriolis::Christoffel {
            self.christoffel(b);
        }
        self.inertia(b);
        self.velocity(b);
    }

    /// Step 1: Normalised inputs, velocities and accelerations of states `s0 .. s0 + b.s`.
    #[inline(always)]
    fn load(&self, b: &mut Block<'_>, states: &StateBatch<'_>, s0: usize) {
        let p = &self.model.p;
        let (n, ld, s) = (p.dof, b.ld, b.s);
        let norm = &p.normalisation;
        for i in 0..n {
            let (c, h, sc) = (norm.q_centre[i], norm.q_half_range[i], norm.qd_scale[i]);
            let [q, qd, qdd] = states.joint(i, s0, s);
            for (k, (&qv, &qdv)) in q.iter().zip(qd).enumerate() {
                let x = (qv - c) / h;
                b.xq[i * ld + k] = x;
                b.xc[i * ld + k] = x;
                b.xc[(n + i) * ld + k] = qdv / sc;
            }
            b.qd[i * ld..i * ld + s].copy_from_slice(qd);
            b.qdd[i * ld..i * ld + s].copy_from_slice(qdd);
            for a in [&mut *b.xq, &mut *b.qd, &mut *b.qdd] {
                a[i * ld + s..(i + 1) * ld].fill(0.0);
            }
            b.xc[i * ld + s..(i + 1) * ld].fill(0.0);
            b.xc[(n + i) * ld + s..(n + i + 1) * ld].fill(0.0);
        }
    }

    /// Step 2: `G^` straight into the output (which it initialises).
    #[inline(always)]
    fn gravity(&self, b: &mut Block<'_>) {
        let (p, ctx) = (&self.model.p, self.ctx);
        let (n, ld) = (p.dof, b.ld);
        let layer = &self.model.prep.g;
        match p.gravity {
            Gravity::Network => {
                layer.activations(ctx, b.xq, b.act_g, b.xw, None);
                ctx.gemm(b.out, b.act_g, &p.g_weights, layer.neurons + 1, n);
            }
            Gravity::Potential => {
                // G_d = g0_d + sum_j w_j grad_jd.
                layer.activations(ctx, b.xq, b.act_g, b.xw, Some(&mut *b.slope_g));
                for (j, w) in p.g_weights[n..].iter().enumerate() {
                    b.slope_g[j * ld..(j + 1) * ld]
                        .iter_mut()
                        .for_each(|g| *g *= w);
                }
                let to = Affine {
                    scale: 1.0,
                    offset: &p.g_weights[..n],
                };
                layer.contract_gradients(ctx, b.xq, b.slope_g, to, b.out, b.tmp);
            }
        }
    }

    /// Step 3: The M layer's activations (and, for the Christoffel form, slopes) and the triangle
    /// of `M^` into `up`.
    #[inline(always)]
    fn mass(&self, b: &mut Block<'_>) {
        let (p, ctx) = (&self.model.p, self.ctx);
        let (t, nm) = (tri_len(p.dof), p.m_layer.neurons());
        let slope = match p.coriolis {
            Coriolis::Christoffel => Some(&mut *b.slope_m),
            Coriolis::Network => None,
        };
        self.model
            .prep
            .m
            .activations(ctx, b.xq, b.act_m, b.xw, slope);
        match &self.model.prep.m_sparse {
            Some(sp) => sp.apply(ctx, b.up, b.act_m, nm, true),
            None => ctx.gemm(b.up, b.act_m, &p.m_weights, nm + 1, t),
        }
    }

    /// Step 4: The Christoffel form's torques, `dM^/dt qd - 1/2 d(qd^T M^ qd)/dq`, added to the
    /// output.
    #[inline(always)]
    fn christoffel(&self, b: &mut Block<'_>) {
        let (p, ctx, prep) = (&self.model.p, self.ctx, &self.model.prep);
        let (n, ld, s) = (p.dof, b.ld, b.s);
        let (t, nm) = (tri_len(n), p.m_layer.neurons());
        // rho_p = (1 or 2) qd_a qd_b over the upper triangle.
        let mut at = 0;
        for a in 0..n {
            for c in a..n {
                let f = if a == c { 1.0 } else { 2.0 };
                let (x, y) = (&b.qd[a * ld..(a + 1) * ld], &b.qd[c * ld..(c + 1) * ld]);
                for ((r, x), y) in b.rho[at * ld..(at + 1) * ld].iter_mut().zip(x).zip(y) {
                    *r = f * x * y;
                }
                at += 1;
            }
        }
        // kappa_j = sum_p W_(1 + j) p rho_p, then g_j = f_j kappa_j in place, and
        // extra_d = -1/2 sum_j kappa_j grad_jd.
        match &prep.m_sparse {
            Some(sp) => sp.kappa(ctx, b.kappa, b.rho),
            None => ctx.gemm(b.kappa, b.rho, &self.model.prep.m_weights_t, t, nm),
        }
        for (g, f) in b.kappa[..nm * ld].iter_mut().zip(&b.slope_m[..nm * ld]) {
            *g *= f;
        }
        let to = Affine {
            scale: -0.5,
            offset: &[0.0; MAX_DOF],
        };
        prep.m
            .contract_gradients(ctx, b.xq, b.kappa, to, b.extra, b.tmp);
        // dM^/dt = Adot W.
        prep.m
            .time_derivatives(ctx, b.xq, b.qd, b.slope_m, b.adot, b.tmp);
        match &prep.m_sparse {
            Some(sp) => sp.apply(ctx, b.updot, b.adot, nm, false),
            None => ctx.gemm(b.updot, b.adot, &p.m_weights, nm + 1, t),
        }
        for i in 0..n {
            let o = &mut b.out[i * ld..i * ld + s];
            for k in 0..n {
                let pk = self.model.tri[i * n + k];
                let ud = &b.updot[pk * ld..pk * ld + s];
                for ((o, u), v) in o.iter_mut().zip(ud).zip(&b.qd[k * ld..k * ld + s]) {
                    *o += u * v;
                }
            }
            for (o, e) in o.iter_mut().zip(&b.extra[i * ld..i * ld + s]) {
                *o += e;
            }
        }
    }

    /// Step 5: `M^ qdd`, added to the output.
    #[inline(always)]
    fn inertia(&self, b: &mut Block<'_>) {
        let n = self.model.p.dof;
        let (ld, s) = (b.ld, b.s);
        for i in 0..n {
            let o = &mut b.out[i * ld..i * ld + s];
            for k in 0..n {
                let u = &b.up[self.model.tri[i * n + k] * ld..][..s];
                for ((o, u), a) in o.iter_mut().zip(u).zip(&b.qdd[k * ld..k * ld + s]) {
                    *o += u * a;
                }
            }
        }
    }

    /// Step 6: `C^ qd` (the network; a residual in the Christoffel form) and the friction
    /// extension, added to the output.
    #[inline(always)]
    fn velocity(&self, b: &mut Block<'_>) {
        let (p, ctx) = (&self.model.p, self.ctx);
        let (n, ld, s) = (p.dof, b.ld, b.s);
        let nc = p.c_layer.neurons() + 1;
        self.model
            .prep
            .c
            .activations(ctx, b.xc, b.act_c, b.xw, None);
        ctx.gemm(b.cm, b.act_c, &p.c_weights, nc, n * n);
        for i in 0..n {
            let o = &mut b.out[i * ld..i * ld + s];
            for k in 0..n {
                let c = &b.cm[(i * n + k) * ld..(i * n + k) * ld + s];
                for ((o, c), v) in o.iter_mut().zip(c).zip(&b.qd[k * ld..k * ld + s]) {
                    *o += c * v;
                }
            }
            if !p.friction.is_empty() {
                for k in 0..n {
                    let fk = p.friction[i * n + k];
                    for (o, v) in o.iter_mut().zip(&b.qd[k * ld..k * ld + s]) {
                        *o += fk * sign(*v);
                    }
                }
            }
        }
    }
}

/// The torques of a batch's states `span.0 .. span.1`, block by block (see
/// [`RbfModel::predict`]).
struct Torques<'a> {
    model: &'a RbfModel,
    states: &'a StateBatch<'a>,
    span: (usize, usize),
    tau: &'a mut [f64],
    scratch: &'a mut Vec<f64>,
    accuracy: Accuracy,
}

impl Vectorised for Torques<'_> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) {
        let (p, len) = (&self.model.p, self.states.len());
        let (mut s0, end) = self.span;
        let need = Block::scratch_len(p, CHUNK.min(end - s0));
        if self.scratch.len() < need {
            self.scratch.resize(need, 0.0);
        }
        while s0 < end {
            let s = CHUNK.min(end - s0);
            let tau = &mut *self.tau;
            block(
                isa,
                self.model,
                self.accuracy,
                self.states,
                (s0, s),
                self.scratch,
                |i, col| {
                    tau[i * len + s0..i * len + s0 + s].copy_from_slice(col);
                },
            );
            s0 += s;
        }
    }
}

/// The torques of states `s0 .. s0 + s` (at most one block), joint `i`'s handed to
/// `write(i, column)`.
#[inline(always)]
fn block<const WIDE: bool, const FMA: bool>(
    isa: Isa<WIDE, FMA>,
    model: &RbfModel,
    accuracy: Accuracy,
    states: &StateBatch<'_>,
    (s0, s): (usize, usize),
    scratch: &mut [f64],
    mut write: impl FnMut(usize, &[f64]),
) {
    let mut b = Block::carve(scratch, &model.p, s);
    let eval = Eval {
        ctx: Ctx {
            isa,
            ld: b.ld,
            accuracy,
        },
        model,
    };
    eval.load(&mut b, states, s0);
    eval.torques(&mut b);
    for i in 0..model.p.dof {
        write(i, b.col(b.out, i));
    }
}

/// The torques of a batch with [`VelocityRows`], block by block (see
/// [`RbfModel::predict_velocity_rows`]).
struct RowsTorques<'a> {
    model: &'a RbfModel,
    states: &'a StateBatch<'a>,
    rows: VelocityRows,
    tau: &'a mut [f64],
    scratch: &'a mut Vec<f64>,
}

impl Vectorised for RowsTorques<'_> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(mut self, isa: Isa<WIDE, FMA>) {
        let (p, rows) = (&self.model.p, self.rows);
        let g = rows.group;
        // Row 0's states per block of positions: the block of every row's copies of them is
        // at most a block.
        let per = (CHUNK / (1 + rows.end - rows.start)).clamp(1, g);
        let need =
            Block::scratch_len(p, per) + Block::scratch_len(p, per * (1 + rows.end - rows.start));
        if self.scratch.len() < need {
            self.scratch.resize(need, 0.0);
        }
        // Row 0 and the rows that repeat it, `per` of row 0's states at a time.
        let mut m0 = 0;
        while m0 < g {
            let s = per.min(g - m0);
            self.repeated_block(isa, (m0, s));
            m0 += s;
        }
    }
}

impl RowsTorques<'_> {
    /// States `m0 .. m0 + s` of row 0 and the same states of every row that repeats it:
    /// steps 1 to 3 on row 0's `s` states, their results copied into a block that holds the
    /// `s` states of every row one row after another (`x_q`, the positions' half of `[x_q,
    /// x_v]`, the M layer's slopes, `M^` and `G^`: all that steps 4 to 6 read of the
    /// positions), then steps 4 to 6 on that block. Every state's arithmetic is the plain
    /// batch's.
    #[inline(always)]
    fn repeated_block<const WIDE: bool, const FMA: bool>(
        &mut self,
        isa: Isa<WIDE, FMA>,
        (m0, s): (usize, usize),
    ) {
        let (model, states, rows) = (self.model, self.states, self.rows);
        let p = &model.p;
        let (n, len, copies) = (p.dof, states.len(), 1 + rows.end - rows.start);
        let (a, rest) = self.scratch.split_at_mut(Block::scratch_len(p, s));
        let mut pos = Block::carve(a, p, s);
        let mut all = Block::carve(rest, p, s * copies);
        let ctx = |ld| Ctx {
            isa,
            ld,
            accuracy: model.accuracy,
        };
        let eval = Eval {
            ctx: ctx(pos.ld),
            model,
        };
        eval.load(&mut pos, states, m0);
        eval.gravity(&mut pos);
        eval.mass(&mut pos);
        let row = |c: usize| if c == 0 { 0 } else { rows.start + c - 1 };
        let (ldp, lda) = (pos.ld, all.ld);
        let columns = |from: &[f64], to: &mut [f64], k: usize| {
            for j in 0..k {
                let src = &from[j * ldp..j * ldp + s];
                let dst = &mut to[j * lda..(j + 1) * lda];
                for c in 0..copies {
                    dst[c * s..(c + 1) * s].copy_from_slice(src);
                }
                dst[copies * s..].fill(0.0);
            }
        };
        let (nm_c, t) = (pos.slope_m.len() / ldp, tri_len(n));
        columns(pos.xq, all.xq, n);
        columns(pos.xc, all.xc, n);
        columns(pos.slope_m, all.slope_m, nm_c);
        columns(pos.up, all.up, t);
        columns(pos.out, all.out, n);
        for i in 0..n {
            let sc = p.normalisation.qd_scale[i];
            for c in 0..copies {
                let [_, qd, qdd] = states.joint(i, row(c) * rows.group + m0, s);
                let at = i * lda + c * s;
                for (k, &v) in qd.iter().enumerate() {
                    all.xc[(n + i) * lda + c * s + k] = v / sc;
                }
                all.qd[at..at + s].copy_from_slice(qd);
                all.qdd[at..at + s].copy_from_slice(qdd);
            }
            let pad = i * lda + copies * s..(i + 1) * lda;
            all.qd[pad.clone()].fill(0.0);
            all.qdd[pad].fill(0.0);
            all.xc[(n + i) * lda + copies * s..(n + i + 1) * lda].fill(0.0);
        }
        let eval = Eval {
            ctx: ctx(lda),
            model,
        };
        eval.motion(&mut all);
        for c in 0..copies {
            let s0 = row(c) * rows.group + m0;
            for i in 0..n {
                let from = &all.out[i * lda + c * s..i * lda + (c + 1) * s];
                self.tau[i * len + s0..i * len + s0 + s].copy_from_slice(from);
            }
        }
    }
}

/// One part of a batch split in two ([`RbfModel::predict_with`]): states `s0 .. s0 + s`, joint
/// `i`'s torques into `tau[i]`.
struct Part<'a, 't> {
    model: &'a RbfModel,
    states: &'a StateBatch<'a>,
    part: (usize, usize),
    tau: &'a mut [&'t mut [f64]],
    scratch: &'a mut [f64],
    accuracy: Accuracy,
}

impl Vectorised for Part<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) {
        let tau = self.tau;
        block(
            isa,
            self.model,
            self.accuracy,
            self.states,
            self.part,
            self.scratch,
            |i, col| {
                tau[i].copy_from_slice(col);
            },
        );
    }
}

/// States per part below which a batch is not split between threads: a part of 16 states
/// takes about 20 us with the shipped model, several times the cost of handing it over.
const SPLIT_MIN: usize = 16;

/// Where a batch of `len` states is split in two for two threads, if it is: a batch of one
/// block that would otherwise run on one core (a line search's single candidate, 36 states),
/// at a multiple of [`PAD`] so that the parts' padded rows are the whole's.
pub(super) fn split_point(len: usize) -> Option<usize> {
    let first = len / 2 / PAD * PAD;
    (len <= CHUNK && first >= SPLIT_MIN && rayon::current_num_threads() > 1).then_some(first)
}

/// Steps 1 and 3 on one state: the triangle of `M^`.
struct MassTriangle<'a> {
    model: &'a RbfModel,
    q: &'a [f64],
    up: &'a mut [f64],
    scratch: &'a mut Vec<f64>,
}

impl Vectorised for MassTriangle<'_> {
    type Output = ();

    #[inline(always)]
    fn run<const WIDE: bool, const FMA: bool>(self, isa: Isa<WIDE, FMA>) {
        let p = &self.model.p;
        let n = p.dof;
        let need = Block::scratch_len(p, 1);
        if self.scratch.len() < need {
            self.scratch.resize(need, 0.0);
        }
        let zero = [0.0; MAX_DOF];
        let states = StateBatch::new(n, 1, self.q, &zero[..n], &zero[..n]);
        let mut b = Block::carve(self.scratch, p, 1);
        let eval = Eval {
            ctx: Ctx {
                isa,
                ld: b.ld,
                accuracy: self.model.accuracy,
            },
            model: self.model,
        };
        eval.load(&mut b, &states, 0);
        eval.mass(&mut b);
        for (k, u) in self.up[..tri_len(n)].iter_mut().enumerate() {
            *u = b.up[k * b.ld];
        }
    }
}

impl RbfModel {
    /// Torques of `states` into `tau` (joint-major like the states) on `kernels`, with the
    /// model's own [`Accuracy`].
    ///
    /// # Panics
    ///
    /// If the states are not of the model's joints or `tau` is shorter than theirs.
    pub(super) fn predict(
        &self,
        states: &StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
        kernels: Kernels,
    ) {
        self.predict_with(states, tau, scratch, kernels, self.accuracy);
    }

    /// [`predict`](Self::predict) with the kernels evaluated at `accuracy`.
    pub(super) fn predict_with(
        &self,
        states: &StateBatch<'_>,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
        kernels: Kernels,
        accuracy: Accuracy,
    ) {
        let n = self.p.dof;
        states.check(n, tau);
        let len = states.len();
        if let Some(first) = split_point(len) {
            // Two parts on two threads, each into its own rows of `tau` and its own scratch.
            let (na, nb) = (
                Block::scratch_len(&self.p, first),
                Block::scratch_len(&self.p, len - first),
            );
            if scratch.len() < na + nb {
                scratch.resize(na + nb, 0.0);
            }
            let (sa, sb) = scratch.split_at_mut(na);
            let mut a: [&mut [f64]; MAX_DOF] = Default::default();
            let mut b: [&mut [f64]; MAX_DOF] = Default::default();
            for ((row, a), b) in tau[..n * len].chunks_exact_mut(len).zip(&mut a).zip(&mut b) {
                (*a, *b) = row.split_at_mut(first);
            }
            let part = |part, tau, scratch| Part {
                model: self,
                states,
                part,
                tau,
                scratch,
                accuracy,
            };
            rayon::join(
                || dispatch(part((0, first), &mut a[..n], sa), kernels),
                || {
                    dispatch(
                        part((first, len - first), &mut b[..n], &mut sb[..nb]),
                        kernels,
                    )
                },
            );
            return;
        }
        let job = Torques {
            model: self,
            states,
            span: (0, len),
            tau,
            scratch,
            accuracy,
        };
        dispatch(job, kernels);
    }

    /// [`predict`](Self::predict) of a batch whose `rows` repeat the positions and
    /// accelerations of its first row ([`VelocityRows`]): the G and M networks (steps 2 and 3,
    /// functions of `q` alone) are evaluated once for those rows. The torques are the plain
    /// batch's, bit for bit: every state's arithmetic is the same.
    ///
    /// # Panics
    ///
    /// As `predict`, and if `rows` do not [fit](VelocityRows::fits) the batch.
    pub(super) fn predict_velocity_rows(
        &self,
        states: &StateBatch<'_>,
        rows: VelocityRows,
        tau: &mut [f64],
        scratch: &mut Vec<f64>,
        kernels: Kernels,
    ) {
        states.check(self.p.dof, tau);
        assert!(
            rows.fits(states.len()),
            "velocity rows {rows:?} do not fit a batch of {} states",
            states.len()
        );
        rows.debug_check(states);
        // The states of no repeating row as a plain batch, each span its own job (one job
        // for all would be too large for the compiler to inline the steps into).
        let g = rows.group;
        for span in [(g, rows.start * g), (rows.end * g, states.len())] {
            if span.0 < span.1 {
                let job = Torques {
                    model: self,
                    states,
                    span,
                    tau: &mut *tau,
                    scratch: &mut *scratch,
                    accuracy: self.accuracy,
                };
                dispatch(job, kernels);
            }
        }
        let job = RowsTorques {
            model: self,
            states,
            rows,
            tau,
            scratch,
        };
        dispatch(job, kernels);
    }

    /// The upper triangle of `M^(q)` into `up` (`p(i, k)` order).
    pub(super) fn mass_triangle(&self, q: &[f64], up: &mut [f64], scratch: &mut Vec<f64>) {
        let job = MassTriangle {
            model: self,
            q,
            up,
            scratch,
        };
        dispatch(job, Kernels::Best);
    }
}
