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

use super::fastconv::{
    bn_relu_bwd, bn_relu_fwd, conv3x3_dw, conv3x3_fwd, flip_weights, pointwise_bwd, pointwise_fwd,
    pool_bwd, pool_fwd, BnReluBwd, Geom, Pointwise, PwDims,
};
use super::{kernel_head, ConvBn, Head, Level, UNet, BN_EPS};

/// What the backward needs of one conv → batch norm → ReLU block.
struct Block {
    /// The convolution's output (batch norm's input).
    y: Vec<f32>,
    /// The block's output.
    a: Vec<f32>,
    mean: Vec<f64>,
    var: Vec<f64>,
}

struct LevelRec {
    first: Block,
    second: Block,
    /// The level's output after 2×2 max-pooling (encoder levels only).
    pooled: Vec<f32>,
}

struct UpRec {
    /// The transposed convolution's output.
    up: Vec<f32>,
    conv: Block,
}

/// The activations of one training-mode forward pass ([`UNet::forward_tape`]).
pub struct Tape {
    x: Vec<f32>,
    n: usize,
    h: usize,
    w: usize,
    enc: Vec<LevelRec>,
    mid: LevelRec,
    /// Decoder level `i` at index `i`.
    dec: Vec<UpRec>,
    /// Kernel head: the linear noisy rgb and the head's forward record.
    kernel: Option<(Vec<f32>, kernel_head::Fwd)>,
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
    fn tape_fwd(&self, parts: &[(&[f32], usize)], g: Geom) -> Result<Block> {
        let wt = self.conv.weight();
        let co = wt.dim(0)?;
        let (gamma, beta) = self.bn.weight_and_bias().expect("affine batch norm");
        let y = conv3x3_fwd(parts, &values(wt)?, g, co);
        let hw = g.h * g.w;
        let (gv, bv) = (values(gamma)?, values(beta)?);
        let (a, mean, var) = bn_relu_fwd(&y, &gv, &bv, g.n, co, hw, BN_EPS);
        self.update_running(&mean, &var, (g.n * hw) as f64)?;
        Ok(Block { y, a, mean, var })
    }

    /// Gradients of the weights, batch norm's scale and shift, and (when `need_dx`) of each
    /// input part, from the gradient `da` of the block's output.
    fn tape_bwd(
        &self,
        parts: &[(&[f32], usize)],
        g: Geom,
        rec: Block,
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

impl UNet {
    /// Whether [`UNet::forward_tape`] runs this model on `x` (lightspeed's kernels, f32).
    pub fn tape_supported(&self, x: &Tensor) -> bool {
        self.kernels == super::Kernels::Fast
            && x.dtype() == DType::F32
            && self.head.weight().dtype() == DType::F32
            && x.device().is_cpu()
    }

    /// Training-mode forward pass (batch statistics, running statistics updated) that keeps
    /// what [`UNet::backward_tape`] needs. The output equals `forward_t(x, true)`.
    pub fn forward_tape(&self, x: &Tensor) -> Result<(Tensor, Tape)> {
        let (n, cin, h, w) = x.dims4()?;
        let xv = values(x)?;
        let res = |i: usize| (h >> i, w >> i);
        let mut enc: Vec<LevelRec> = vec![];
        let mut c = cin;
        for (i, l) in self.enc.iter().enumerate() {
            let input: &[f32] = match enc.last() {
                Some(prev) => &prev.pooled,
                None => &xv,
            };
            let rec = level_fwd(l, input, geom(n, c, res(i)), true)?;
            c = l.b.conv.weight().dim(0)?;
            enc.push(rec);
        }
        let d = self.enc.len();
        let input: &[f32] = match enc.last() {
            Some(prev) => &prev.pooled,
            None => &xv,
        };
        let mid = level_fwd(&self.mid, input, geom(n, c, res(d)), false)?;
        c = self.mid.b.conv.weight().dim(0)?;
        let mut dec: Vec<Option<UpRec>> = (0..d).map(|_| None).collect();
        for i in (0..d).rev() {
            let up_w = self.dec[i].up.weight();
            let below: &[f32] = match dec.get(i + 1).and_then(|r| r.as_ref()) {
                Some(r) => &r.conv.a,
                None => &mid.second.a,
            };
            let (bh, bw) = res(i + 1);
            let up = pw_fwd(true, below, (n, c, bh, bw), up_w, self.dec[i].up.bias())?;
            let cu = up_w.dim(1)?;
            let skip = &enc[i].second.a;
            let parts = [(&up[..], cu), (&skip[..], cu)];
            let conv = self.dec[i].conv.tape_fwd(&parts, geom(n, 2 * cu, res(i)))?;
            c = cu;
            dec[i] = Some(UpRec { up, conv });
        }
        let dec: Vec<UpRec> = dec
            .into_iter()
            .map(|r| r.expect("decoder level ran"))
            .collect();
        let top = match dec.first() {
            Some(r) => &r.conv.a,
            None => &mid.second.a,
        };
        let out = pw_fwd(
            false,
            top,
            (n, c, h, w),
            self.head.weight(),
            self.head.bias(),
        )?;
        let (out, kernel) = match self.config.head {
            Head::Direct => (out, None),
            Head::Kernel => {
                let g = kernel_head::Geom::of(&self.config, n, h, w);
                let rgb0 = self.config.radiance_channels()[0];
                let lin = kernel_head::linear_rgb(&xv, cin, rgb0, &g);
                let mut f = kernel_head::forward(&out, &lin, &g);
                (std::mem::take(&mut f.out), Some((lin, f)))
            }
        };
        let out = Tensor::from_vec(out, (n, 3, h, w), x.device())?;
        let tape = Tape {
            x: xv,
            n,
            h,
            w,
            enc,
            mid,
            dec,
            kernel,
        };
        Ok((out, tape))
    }

    /// The gradient of every trainable parameter from `dout`, the loss's gradient with respect
    /// to the output of [`UNet::forward_tape`].
    pub fn backward_tape(&self, tape: Tape, dout: &Tensor) -> Result<Grads> {
        let Tape {
            x,
            n,
            h,
            w,
            mut enc,
            mid,
            dec,
            kernel,
        } = tape;
        let res = |i: usize| (h >> i, w >> i);
        let d = self.enc.len();
        let mut grads = Grads::new();
        let mut dy = values(dout)?;
        if let Some((lin, f)) = &kernel {
            dy = kernel_head::backward(&dy, lin, f, &kernel_head::Geom::of(&self.config, n, h, w));
        }
        let wc = |c: &ConvBn| c.conv.weight().dim(0);
        let c0 = match self.dec.first() {
            Some(u) => wc(&u.conv)?,
            None => wc(&self.mid.b)?,
        };
        let head = (self.head.weight(), self.head.bias());
        let mut dec = dec.into_iter().map(Some).collect::<Vec<_>>();
        let top: &[f32] = match dec.first().and_then(|r| r.as_ref()) {
            Some(r) => &r.conv.a,
            None => &mid.second.a,
        };
        let mut dh = pw_bwd(false, top, (n, c0, h, w), head, &dy, &mut grads)?;
        // decoder, top to bottom: the gradients of the skip connections wait for their level
        let mut dskips: Vec<Vec<f32>> = vec![];
        for i in 0..d {
            let rec = dec[i].take().expect("decoder level recorded");
            let cu = self.dec[i].up.weight().dim(1)?;
            let UpRec { up, conv } = rec;
            let skip = &enc[i].second.a;
            let parts = [(&up[..], cu), (&skip[..], cu)];
            let g = geom(n, 2 * cu, res(i));
            let mut dparts = self.dec[i]
                .conv
                .tape_bwd(&parts, g, conv, &dh, true, &mut grads)?;
            let dskip = dparts.pop().expect("two parts");
            let dup = dparts.pop().expect("two parts");
            dskips.push(dskip);
            let below: &[f32] = match dec.get(i + 1).and_then(|r| r.as_ref()) {
                Some(r) => &r.conv.a,
                None => &mid.second.a,
            };
            let cb = self.dec[i].up.weight().dim(0)?;
            let (bh, bw) = res(i + 1);
            let up_p = (self.dec[i].up.weight(), self.dec[i].up.bias());
            dh = pw_bwd(true, below, (n, cb, bh, bw), up_p, &dup, &mut grads)?;
        }
        // bottleneck
        let input_mid: &[f32] = match enc.last() {
            Some(l) => &l.pooled,
            None => &x,
        };
        let cm = match self.enc.last() {
            Some(l) => wc(&l.b)?,
            None => self.config.in_channels(),
        };
        dh = level_bwd(
            &self.mid,
            input_mid,
            geom(n, cm, res(d)),
            mid,
            dh,
            d > 0,
            &mut grads,
        )?;
        // encoder, bottom to top: max-pool's gradient plus the skip connection's
        for i in (0..d).rev() {
            let rec = enc.pop().expect("encoder level recorded");
            let l = &self.enc[i];
            let (lh, lw) = res(i);
            let mut da = pool_bwd(&rec.second.a, &dh, lh, lw);
            let dskip = &dskips[i];
            da.iter_mut().zip(dskip).for_each(|(a, b)| *a += *b);
            let (input, cin): (&[f32], usize) = match enc.last() {
                Some(prev) => (&prev.pooled, wc(&self.enc[i - 1].b)?),
                None => (&x, self.config.in_channels()),
            };
            dh = level_bwd(l, input, geom(n, cin, res(i)), rec, da, i > 0, &mut grads)?;
        }
        Ok(grads)
    }
}

/// Two blocks, then (encoder levels) 2×2 max-pooling.
fn level_fwd(l: &Level, input: &[f32], g: Geom, pool: bool) -> Result<LevelRec> {
    let first = l.a.tape_fwd(&[(input, g.c)], g)?;
    let c1 = l.a.conv.weight().dim(0)?;
    let second = l.b.tape_fwd(&[(&first.a, c1)], Geom { c: c1, ..g })?;
    let pooled = if pool {
        pool_fwd(&second.a, g.h, g.w)
    } else {
        vec![]
    };
    Ok(LevelRec {
        first,
        second,
        pooled,
    })
}

/// Backward of a level's two blocks from the gradient of its second block's output; returns
/// the gradient of the level's input (empty when `need_dx` is false).
fn level_bwd(
    l: &Level,
    input: &[f32],
    g: Geom,
    rec: LevelRec,
    da: Vec<f32>,
    need_dx: bool,
    grads: &mut Grads,
) -> Result<Vec<f32>> {
    let c1 = l.a.conv.weight().dim(0)?;
    let LevelRec { first, second, .. } = rec;
    let g2 = Geom { c: c1, ..g };
    let mut d1 =
        l.b.tape_bwd(&[(&first.a, c1)], g2, second, &da, true, grads)?;
    let d1 = d1.pop().expect("one part");
    let mut d0 =
        l.a.tape_bwd(&[(input, g.c)], g, first, &d1, need_dx, grads)?;
    Ok(d0.pop().unwrap_or_default())
}
