//! The training step on lightspeed's kernels with a hand-written backward pass.
//!
//! With every op a candle custom op, a width-16 step still spent a third of its time outside
//! the kernels: candle's autograd accumulates each gradient as `zeros_like + add` (a fresh
//! zeroed buffer and one more pass over every 8 MB activation gradient, run on the calling
//! thread), and it computes the input gradient of the first convolution, which nothing
//! needs. Here the forward pass records the activations the backward needs ([`Tape`]), and
//! the backward calls the same kernels in reverse order on plain buffers: each gradient is
//! written once, the two gradients of a skip connection are added in place, the input
//! gradient is skipped. Only the loss stays on candle's autograd (its gradient with respect to
//! the network output is the backward's starting point). Same kernels and formulas, so the
//! gradients equal the autograd ones (tested to 1e-5 in `tests/gradcheck.rs`); the step times
//! are in the README ("Training speed").

use candle_core::{DType, Layout, Result, Tensor};

use super::arch::Layer;
use super::{kernel_head, Block, ConvBn, Head, UNet, BN_EPS};
use crate::kernels::{
    bn_relu_bwd, bn_relu_fwd, conv3x3_dw, conv3x3_fwd, flip_weights, pointwise_bwd, pointwise_fwd,
    pool_bwd, pool_fwd, space_to_depth2_slice, BnReluBwd, Geom, Pointwise, PwDims,
};

/// What the backward needs of one conv → batch norm → ReLU block.
struct ConvRec {
    /// The convolution's output (batch norm's input).
    y: Vec<f32>,
    /// The block's output.
    a: Vec<f32>,
    mean: Vec<f64>,
    var: Vec<f64>,
}

/// What the backward needs of one layer of [`super::arch::layers`].
enum Rec {
    Conv {
        block: ConvRec,
        /// An encoder level's output after 2×2 max-pooling (what the next layer reads).
        pooled: Option<Vec<f32>>,
    },
    /// A transposed or 1×1 convolution's output.
    Out(Vec<f32>),
    /// The stem's output and its input rearranged by space-to-depth (what the weight's
    /// gradient reads).
    Stem { out: Vec<f32>, s2d: Vec<f32> },
}

impl Rec {
    /// What the next layer reads.
    fn output(&self) -> &[f32] {
        match self {
            Rec::Conv {
                pooled: Some(p), ..
            } => p,
            Rec::Conv { block, .. } => &block.a,
            Rec::Out(v) | Rec::Stem { out: v, .. } => v,
        }
    }
    /// A conv's own output (before pooling): an encoder level's skip.
    fn activation(&self) -> &[f32] {
        match self {
            Rec::Conv { block, .. } => &block.a,
            Rec::Out(v) | Rec::Stem { out: v, .. } => v,
        }
    }
}

/// The activations of one training-mode forward pass ([`UNet::forward_tape`]).
pub struct Tape {
    x: Vec<f32>,
    n: usize,
    h: usize,
    w: usize,
    /// One record per layer, in table order.
    recs: Vec<Rec>,
    /// Kernel head: the linear noisy rgb and the head's forward record.
    kernel: Option<(Vec<f32>, kernel_head::Fwd)>,
    /// Recurrent model: the blend's forward record.
    blend: Option<super::recurrent::Fwd>,
    /// Albedo-detail model: the linear albedo, the head's filter on it, the detail's record.
    detail: Option<(Vec<f32>, kernel_head::Fwd, super::detail::Fwd)>,
}

/// The head's geometry for filtering the albedo (`model::detail`): linear in and out.
fn albedo_geom(cfg: &super::ModelConfig, n: usize, h: usize, w: usize) -> kernel_head::Geom {
    kernel_head::Geom {
        log: false,
        ..kernel_head::Geom::of(cfg, n, h, w)
    }
}

/// (parameter, its gradient) pairs.
pub type Grads = Vec<(Tensor, Tensor)>;

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

fn push(grads: &mut Grads, param: &Tensor, g: Vec<f32>) -> Result<()> {
    let t = Tensor::from_vec(g, param.shape(), param.device())?;
    grads.push((param.clone(), t));
    Ok(())
}

fn geom(n: usize, c: usize, (h, w): (usize, usize)) -> Geom {
    Geom { n, c, h, w }
}

impl ConvBn {
    fn tape_fwd(&self, parts: &[(&[f32], usize)], g: Geom) -> Result<ConvRec> {
        let wt = self.conv.weight();
        let co = wt.dim(0)?;
        let (gamma, beta) = self.bn.weight_and_bias().expect("affine batch norm");
        let y = conv3x3_fwd(parts, &values(wt)?, g, co);
        let hw = g.h * g.w;
        let (gv, bv) = (values(gamma)?, values(beta)?);
        let (a, mean, var) = bn_relu_fwd(&y, &gv, &bv, g.n, co, hw, BN_EPS);
        self.update_running(&mean, &var, (g.n * hw) as f64)?;
        Ok(ConvRec { y, a, mean, var })
    }

    /// Gradients of the weights, batch norm's scale and shift, and (when `need_dx`) of each
    /// input part, from the gradient `da` of the block's output.
    fn tape_bwd(
        &self,
        parts: &[(&[f32], usize)],
        g: Geom,
        rec: ConvRec,
        da: &[f32],
        need_dx: bool,
        grads: &mut Grads,
    ) -> Result<Vec<Vec<f32>>> {
        let wt = self.conv.weight();
        let co = wt.dim(0)?;
        let hw = g.h * g.w;
        let (gamma, beta) = self.bn.weight_and_bias().expect("affine batch norm");
        let op = BnReluBwd::new(gamma, beta, rec.mean, rec.var, BN_EPS)?;
        let mut dy = bn_relu_bwd((&rec.y, da), &op, (g.n, co, hw));
        let len = g.n * co * hw;
        push(grads, gamma, dy[len..len + co].to_vec())?;
        push(grads, beta, dy[len + co..].to_vec())?;
        dy.truncate(len);
        push(grads, wt, conv3x3_dw(parts, &dy, g, co))?;
        if !need_dx {
            return Ok(vec![]);
        }
        let flipped = flip_weights(&values(wt)?, co, g.c);
        let gd = geom(g.n, co, (g.h, g.w));
        let mut lo = 0;
        let mut out = vec![];
        for &(_, c) in parts {
            let rows = &flipped[lo * co * 9..(lo + c) * co * 9];
            out.push(conv3x3_fwd(&[(&dy, co)], rows, gd, c));
            lo += c;
        }
        Ok(out)
    }
}

/// The op and sizes of a 1×1 (`up` false) or 2×2 stride-2 transposed (`up` true) convolution
/// of an `[n, c, h, w]` input.
fn pw_op(
    up: bool,
    dims: (usize, usize, usize, usize),
    weight: &Tensor,
) -> Result<(Pointwise, PwDims)> {
    let op = Pointwise { up };
    let d = op.dims(
        &Layout::contiguous(dims),
        &Layout::contiguous(weight.shape()),
    )?;
    Ok((op, d))
}

/// The 1×1 convolution (`up` false) or 2×2 stride-2 transposed convolution (`up` true) of
/// `x [n, c, h, w]`.
fn pw_fwd(
    up: bool,
    x: &[f32],
    dims: (usize, usize, usize, usize),
    weight: &Tensor,
    bias: Option<&Tensor>,
) -> Result<Vec<f32>> {
    let (op, d) = pw_op(up, dims, weight)?;
    let b = match bias {
        Some(b) => values(b)?,
        None => vec![0.0; d.co],
    };
    Ok(pointwise_fwd(op, x, &values(weight)?, &b, &d))
}

/// Backward of [`pw_fwd`]: pushes the weight and bias gradients, returns the input gradient.
fn pw_bwd(
    up: bool,
    x: &[f32],
    dims: (usize, usize, usize, usize),
    (weight, bias): (&Tensor, Option<&Tensor>),
    dy: &[f32],
    grads: &mut Grads,
) -> Result<Vec<f32>> {
    let (op, d) = pw_op(up, dims, weight)?;
    let a = values(weight)?;
    let mut flat = pointwise_bwd(op, x, &a, dy, &d);
    let xlen = x.len();
    push(grads, weight, flat[xlen..xlen + a.len()].to_vec())?;
    if let Some(b) = bias {
        push(grads, b, flat[xlen + a.len()..].to_vec())?;
    }
    flat.truncate(xlen);
    Ok(flat)
}

/// The stem's 2×2 stride-2 weight `[co, c, 2, 2]` as the 1×1 one of its space-to-depth
/// input (`[co, 4c, 1, 1]`, the same values).
fn stem_as_1x1(weight: &Tensor) -> Result<Tensor> {
    let (co, c, _, _) = weight.dims4()?;
    weight.reshape((co, c * 4, 1, 1))
}

/// The input of layer `k`: the previous layer's output (the features for the first), and
/// for a decoder conv the skip it concatenates, each with its channels.
fn parts<'a>(table: &[Layer], recs: &'a [Rec], x: &'a [f32], k: usize) -> Vec<(&'a [f32], usize)> {
    let l = &table[k];
    let prev = match k {
        0 => x,
        _ => recs[k - 1].output(),
    };
    match l.cat_skip {
        Some(i) => {
            let s = skip_layer(table, i);
            let cs = table[s].cout;
            vec![(prev, l.cin - cs), (recs[s].activation(), cs)]
        }
        None => vec![(prev, l.cin)],
    }
}

/// The index of the layer whose output is encoder level `i`'s skip.
fn skip_layer(table: &[Layer], i: usize) -> usize {
    table
        .iter()
        .position(|l| l.skip_then_pool == Some(i))
        .expect("every skip has its encoder conv")
}

impl UNet {
    /// Whether [`UNet::forward_tape`] runs this model on `x` (lightspeed's kernels, f32).
    pub fn tape_supported(&self, x: &Tensor) -> bool {
        self.kernels == super::Kernels::Fast
            && x.dtype() == DType::F32
            && self.head_weight().dtype() == DType::F32
            && x.device().is_cpu()
    }

    /// Training-mode forward pass (batch statistics, running statistics updated) that keeps
    /// what [`UNet::backward_tape`] needs, walking [`super::arch::layers`]. The output equals
    /// `forward_t(x, true)`.
    pub fn forward_tape(&self, x: &Tensor) -> Result<(Tensor, Tape)> {
        let (n, cin, h, w) = x.dims4()?;
        let xv = values(x)?;
        let table = &self.arch;
        let mut recs: Vec<Rec> = Vec::with_capacity(table.len());
        for (k, (l, b)) in table.iter().zip(&self.blocks).enumerate() {
            let res = (h >> l.level, w >> l.level);
            let rec = {
                let parts = parts(table, &recs, &xv, k);
                let g = geom(n, l.cin, res);
                match b {
                    Block::Conv(cb) => {
                        let block = cb.tape_fwd(&parts, g)?;
                        let pooled = l.skip_then_pool.map(|_| pool_fwd(&block.a, res.0, res.1));
                        Rec::Conv { block, pooled }
                    }
                    Block::Up(u) => {
                        let (bh, bw) = (res.0 / 2, res.1 / 2);
                        Rec::Out(pw_fwd(
                            true,
                            parts[0].0,
                            (n, l.cin, bh, bw),
                            u.weight(),
                            u.bias(),
                        )?)
                    }
                    Block::Head(hd) => Rec::Out(pw_fwd(
                        false,
                        parts[0].0,
                        (n, l.cin, res.0, res.1),
                        hd.weight(),
                        hd.bias(),
                    )?),
                    Block::Stem(st) => {
                        let s2d = space_to_depth2_slice(parts[0].0, (n, l.cin, h, w));
                        let dims = (n, 4 * l.cin, res.0, res.1);
                        let out = pw_fwd(false, &s2d, dims, &stem_as_1x1(st.weight())?, st.bias())?;
                        Rec::Stem { out, s2d }
                    }
                }
            };
            recs.push(rec);
        }
        let out = match recs.pop() {
            Some(Rec::Out(v)) => v,
            _ => unreachable!("the table ends with the head"),
        };
        let hw = h * w;
        let (out, blend_logit) = if self.config.recurrent || self.config.albedo_detail {
            let l = self.config.head_channels() - 1;
            let (o, b) = super::recurrent::split_logits(&out, n, l, hw);
            (o, Some(b))
        } else {
            (out, None)
        };
        // (the kernel head's logits stay for the albedo detail's second filter)
        let (out, kernel, logits) = match self.config.head {
            Head::Direct => (out, None, vec![]),
            Head::Kernel => {
                let g = kernel_head::Geom::of(&self.config, n, h, w);
                let rgb0 = self.config.radiance_channels()[0];
                let lin = kernel_head::linear_rgb(&xv, cin, rgb0, &g);
                let mut f = kernel_head::forward(&out, &lin, &g);
                (std::mem::take(&mut f.out), Some((lin, f)), out)
            }
        };
        let mut detail = None;
        let (out, blend) = match blend_logit {
            Some(b) if self.config.albedo_detail => {
                let g = albedo_geom(&self.config, n, h, w);
                let a = super::detail::albedo_of(&self.config, &xv, n, hw);
                let lin = kernel_head::linear_rgb(&a, 3, 0, &g);
                let fa = kernel_head::forward(&logits, &lin, &g);
                let (o, fd) = super::detail::forward(&self.config, &out, &fa.out, &b, &xv, n, hw);
                detail = Some((lin, fa, fd));
                (o, None)
            }
            Some(b) => {
                let (o, f) = super::recurrent::forward(&self.config, &out, &b, &xv, n, hw);
                (o, Some(f))
            }
            None => (out, None),
        };
        let out = Tensor::from_vec(out, (n, 3, h, w), x.device())?;
        let tape = Tape {
            x: xv,
            n,
            h,
            w,
            recs,
            kernel,
            blend,
            detail,
        };
        Ok((out, tape))
    }

    /// The gradient of every trainable parameter from `dout`, the loss's gradient with respect
    /// to the output of [`UNet::forward_tape`]: the table walked backwards, each gradient
    /// written once; a skip's gradient waits for its encoder level and is added there to
    /// max-pool's.
    pub fn backward_tape(&self, tape: Tape, dout: &Tensor) -> Result<Grads> {
        let Tape {
            x,
            n,
            h,
            w,
            mut recs,
            kernel,
            blend,
            detail,
        } = tape;
        let table = &self.arch;
        let mut grads = Grads::new();
        let mut dh = values(dout)?;
        let mut dlogit = None;
        if let Some(f) = &blend {
            let (dy, dl) = super::recurrent::backward(&self.config, &dh, f, n, h * w);
            dh = dy;
            dlogit = Some(dl);
        }
        let mut dalbedo = None;
        if let Some((_, _, f)) = &detail {
            let (dy, dt, dl) = super::detail::backward(&self.config, &dh, f, n, h * w);
            dh = dy;
            dalbedo = Some(dt);
            dlogit = Some(dl);
        }
        if let Some((lin, f)) = &kernel {
            dh = kernel_head::backward(&dh, lin, f, &kernel_head::Geom::of(&self.config, n, h, w));
        }
        if let (Some((lin, fa, _)), Some(dt)) = (&detail, dalbedo) {
            let g = albedo_geom(&self.config, n, h, w);
            let da = kernel_head::backward(&dt, lin, fa, &g);
            for (a, b) in dh.iter_mut().zip(da) {
                *a += b;
            }
        }
        if let Some(dl) = dlogit {
            let l = self.config.head_channels() - 1;
            dh = super::recurrent::join_logits(&dh, &dl, n, l, h * w);
        }
        let mut dskips: Vec<Option<Vec<f32>>> = vec![None; self.config.depth];
        for k in (0..table.len()).rev() {
            let l = &table[k];
            let res = (h >> l.level, w >> l.level);
            let need_dx = k > 0;
            // the head's record was taken by the forward pass (it made the output)
            let rec = if k + 1 == table.len() {
                None
            } else {
                Some(recs.pop().expect("one record per layer"))
            };
            let parts = parts(table, &recs, &x, k);
            let g = geom(n, l.cin, res);
            dh = match (&self.blocks[k], rec) {
                (Block::Head(hd), None) => pw_bwd(
                    false,
                    parts[0].0,
                    (n, l.cin, res.0, res.1),
                    (hd.weight(), hd.bias()),
                    &dh,
                    &mut grads,
                )?,
                (Block::Stem(st), Some(Rec::Stem { s2d, .. })) => {
                    // the first layer: its weight's gradient only (the input's is not needed)
                    let w1 = stem_as_1x1(st.weight())?;
                    let mut g = Grads::new();
                    let dims = (n, 4 * l.cin, res.0, res.1);
                    pw_bwd(false, &s2d, dims, (&w1, st.bias()), &dh, &mut g)?;
                    for (p, d) in g {
                        let param = if p.id() == w1.id() { st.weight() } else { &p };
                        grads.push((param.clone(), d.reshape(param.shape())?));
                    }
                    vec![]
                }
                // a decoder's up, or a stem model's transposed head (no record: it made the output)
                (Block::Up(u), None | Some(Rec::Out(_))) => pw_bwd(
                    true,
                    parts[0].0,
                    (n, l.cin, res.0 / 2, res.1 / 2),
                    (u.weight(), u.bias()),
                    &dh,
                    &mut grads,
                )?,
                (Block::Conv(cb), Some(Rec::Conv { block, pooled })) => {
                    let da = match (l.skip_then_pool, pooled) {
                        (Some(i), Some(_)) => {
                            let mut da = pool_bwd(&block.a, &dh, res.0, res.1);
                            let dskip = dskips[i].take().expect("the decoder ran first");
                            da.iter_mut().zip(&dskip).for_each(|(a, b)| *a += *b);
                            da
                        }
                        _ => std::mem::take(&mut dh),
                    };
                    let mut d = cb.tape_bwd(&parts, g, block, &da, need_dx, &mut grads)?;
                    if let Some(i) = l.cat_skip {
                        dskips[i] = d.pop();
                    }
                    d.pop().unwrap_or_default()
                }
                _ => unreachable!("records match the table"),
            };
        }
        Ok(grads)
    }
}
