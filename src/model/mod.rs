//! The UNet and its configuration.
//!
//! Encoder level `i` (width `w·2^i`): 2 × (conv 3×3 → batch norm → ReLU), then 2×2 max-pool.
//! Bottleneck: the same block without pooling at twice the deepest width (`w·2^depth`).
//! Decoder level `i`: ConvTranspose 2×2 stride 2 to width `w·2^i`, concatenate the encoder
//! output of level `i` (skip connection), then conv 3×3 → batch norm → ReLU. A final 1×1 conv
//! maps to 3 channels (direct head) or to k² per-pixel filter weights that average the noisy
//! frame ([`Head::Kernel`], see [`kernel_head`]). Convolutions followed by batch norm have no
//! bias (batch norm's shift makes it redundant; export folds batch norm into the convolution
//! anyway).
//!
//! Checkpoint layout (VarBuilder paths): `enc{i}.conv{1,2}`, `enc{i}.bn{1,2}`,
//! `mid.conv{1,2}`, `mid.bn{1,2}`, `dec{i}.up`, `dec{i}.conv`, `dec{i}.bn`, `head`.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{
    BatchNorm, Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig, Module, ModuleT,
    VarBuilder,
};
use rand::{Rng, SeedableRng};

use crate::data::FeatureList;

pub mod fastconv;
pub mod folded;
pub mod kernel_head;
pub mod tape;

/// Which convolution kernels the model runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kernels {
    /// lightspeed's matmul-based convolutions (`fastconv`), the default.
    Fast,
    /// candle's built-in `conv2d` / `conv_transpose2d` (the reference).
    Candle,
}

/// How HDR radiance enters and leaves the network.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Transform {
    /// `log(1+x)` on the `rgb` input channels and on the target; the output is `exp(y)-1`.
    Log1p,
    /// Linear radiance in and out.
    None,
    /// Albedo demodulation: the `rgb` channels enter as `log(1 + rgb / (albedo + ε))` with the
    /// `albedo` feature of the same pixel and colour channel, the target likewise, and the
    /// output is `(exp(y) − 1) · (albedo + ε)`, ε = [`DEMOD_EPS`]. The network then denoises
    /// lighting, not texture: the surface colour comes back from the (nearly noise-free)
    /// albedo buffer instead of being painted from memory. Needs the `albedo` feature.
    Demod,
}

/// ε of [`Transform::Demod`]: where the albedo is 0 (sky, emitters without a diffuse or glossy
/// colour, glass seen through) the radiance is divided by ε and multiplied back by it, so no
/// pixel is lost or special-cased; at 0.01 an albedo of 1 % is still half demodulated.
pub const DEMOD_EPS: f32 = 0.01;

/// What the network's last layer produces (see [`kernel_head`]).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// A 1×1 convolution paints the 3 output channels (the published design).
    #[default]
    Direct,
    /// A 1×1 convolution predicts k² weights per pixel; their softmax averages the k×k
    /// neighbourhood of the frame's own noisy radiance (kernel-predicting, Bako et al. 2017).
    Kernel,
}

impl Head {
    fn is_direct(&self) -> bool {
        *self == Head::Direct
    }
}

fn d_kernel_size() -> usize {
    5
}
fn is_d_kernel_size(k: &usize) -> bool {
    *k == d_kernel_size()
}
fn d_kernel_dilation() -> usize {
    1
}
fn is_d_kernel_dilation(d: &usize) -> bool {
    *d == d_kernel_dilation()
}

/// Everything needed to rebuild a model and feed it: saved as `config.json` next to the
/// weights, copied into the ONNX metadata by export, read back by every later stage.
///
/// The head fields are written only when they differ from their defaults, so a direct-head
/// config serialises exactly as before they existed (and older files read as direct).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelConfig {
    /// Encoder levels (1, 2 or 4).
    pub depth: usize,
    /// Base width: channels of the first encoder level.
    pub width: usize,
    /// Input features, in channel order (see `data::features`).
    pub features: String,
    pub transform: Transform,
    #[serde(default, skip_serializing_if = "Head::is_direct")]
    pub head: Head,
    /// Kernel head: taps per side (odd, 3..=[`kernel_head::MAX_KERNEL_SIZE`]).
    #[serde(default = "d_kernel_size", skip_serializing_if = "is_d_kernel_size")]
    pub kernel_size: usize,
    /// Kernel head: pixels between taps (1..=[`kernel_head::MAX_KERNEL_DILATION`]); the
    /// kernel spans `(size − 1) · dilation + 1` pixels.
    #[serde(
        default = "d_kernel_dilation",
        skip_serializing_if = "is_d_kernel_dilation"
    )]
    pub kernel_dilation: usize,
}

impl Default for ModelConfig {
    /// `lightspeed train`'s defaults.
    fn default() -> Self {
        ModelConfig {
            depth: 1,
            width: 16,
            features: "rgb,albedo,roughness,normal".into(),
            transform: Transform::Log1p,
            head: Head::Direct,
            kernel_size: d_kernel_size(),
            kernel_dilation: d_kernel_dilation(),
        }
    }
}

impl ModelConfig {
    /// Channels of the last 1×1 convolution: 3 (direct) or `kernel_size²` (kernel).
    pub fn head_channels(&self) -> usize {
        match self.head {
            Head::Direct => 3,
            Head::Kernel => self.kernel_size * self.kernel_size,
        }
    }
    pub fn feature_list(&self) -> std::result::Result<FeatureList, crate::data::DataError> {
        self.features.parse()
    }
    pub fn in_channels(&self) -> usize {
        self.feature_list().map(|f| f.channels()).unwrap_or(0)
    }
    /// Indices of the input channels that carry radiance (the `rgb` feature), which the
    /// transform applies to.
    pub fn radiance_channels(&self) -> Vec<usize> {
        let mut out = vec![];
        let mut c = 0;
        if let Ok(list) = self.feature_list() {
            for f in list.0 {
                if f == crate::data::Feature::Rgb {
                    out.extend(c..c + 3);
                }
                c += f.channels();
            }
        }
        out
    }
    /// First channel of the `albedo` feature (3 channels, R, G, B), if the list has it.
    pub fn albedo_channel(&self) -> Option<usize> {
        let list = self.feature_list().ok()?;
        let mut c = 0;
        for f in list.0 {
            if f == crate::data::Feature::Albedo {
                return Some(c);
            }
            c += f.channels();
        }
        None
    }
    /// Every field in range, checked whenever a config is read from a file (config.json, ONNX
    /// metadata): depth 1, 2 or 4, width 1..=1024, a feature list that parses, a transform its
    /// features can feed. A depth of 40 would otherwise allocate until the process dies.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if ![1, 2, 4].contains(&self.depth) {
            return Err(format!("depth must be 1, 2 or 4, got {}", self.depth));
        }
        if !(1..=1024).contains(&self.width) {
            return Err(format!("width must be 1..=1024, got {}", self.width));
        }
        self.feature_list().map_err(|e| e.to_string())?;
        self.check_transform()?;
        self.check_head()
    }
    /// A kernel size that is even, under 3 or over [`kernel_head::MAX_KERNEL_SIZE`], a
    /// dilation outside 1..=[`kernel_head::MAX_KERNEL_DILATION`], or a kernel head without
    /// the `rgb` feature it averages.
    pub fn check_head(&self) -> std::result::Result<(), String> {
        let k = self.kernel_size;
        if k.is_multiple_of(2) || !(3..=kernel_head::MAX_KERNEL_SIZE).contains(&k) {
            return Err(format!(
                "kernel size must be odd and 3..={}, got {k}",
                kernel_head::MAX_KERNEL_SIZE
            ));
        }
        if !(1..=kernel_head::MAX_KERNEL_DILATION).contains(&self.kernel_dilation) {
            return Err(format!(
                "kernel dilation must be 1..={}, got {}",
                kernel_head::MAX_KERNEL_DILATION,
                self.kernel_dilation
            ));
        }
        if self.head == Head::Kernel && self.radiance_channels().len() != 3 {
            return Err(format!(
                "the kernel head averages the noisy rgb: the features must include rgb (got '{}')",
                self.features
            ));
        }
        Ok(())
    }
    /// A transform that the feature list cannot feed: demodulation without albedo, or
    /// without rgb.
    pub fn check_transform(&self) -> std::result::Result<(), String> {
        if self.transform == Transform::Demod
            && (self.albedo_channel().is_none() || self.radiance_channels().len() != 3)
        {
            return Err(format!(
                "transform 'demod' divides rgb by albedo: the features must include rgb and \
                 albedo (got '{}')",
                self.features
            ));
        }
        Ok(())
    }
    /// Height and width must be multiples of this.
    pub fn multiple(&self) -> usize {
        1 << self.depth
    }
}

/// Forward transform of one radiance value (an input rgb channel or a target) whose pixel has
/// albedo `albedo` in the same colour channel (used by [`Transform::Demod`] only).
#[inline]
pub fn transform_in(t: Transform, v: f32, albedo: f32) -> f32 {
    match t {
        Transform::Log1p => fast_ln_1p(v.max(0.0)),
        Transform::None => v,
        Transform::Demod => fast_ln_1p(v.max(0.0) / (albedo.max(0.0) + DEMOD_EPS)),
    }
}

/// Inverse of [`transform_in`] for one network output value (clamped at 0).
#[inline]
pub fn transform_out_value(t: Transform, y: f32, albedo: f32) -> f32 {
    match t {
        Transform::Log1p => fast_exp_m1_relu(y),
        Transform::None => y.max(0.0),
        Transform::Demod => fast_exp_m1_relu(y) * (albedo.max(0.0) + DEMOD_EPS),
    }
}

/// `ln(1 + x)` for `x ≥ 0` (radiance), branch-free so that loops over frames vectorise:
/// libm's scalar `ln_1p` + `exp_m1` over one 64×64 frame's radiance take 0.14 ms, these
/// polynomials 0.04 ms (`cargo run --release --example ort_overhead`), against ONNX Runtime's
/// ~0.6 ms for the whole network. Cephes' `logf` polynomial on `1 + x`; absolute error ≤ 1e-6
/// against `f32::ln_1p` on [0, 1e4] (tested), far below what the network resolves.
#[inline]
pub fn fast_ln_1p(x: f32) -> f32 {
    let u = 1.0 + x.max(0.0);
    let bits = u.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000); // [1, 2)
    let big = m > std::f32::consts::SQRT_2;
    m = if big { m * 0.5 } else { m };
    e += big as i32;
    let f = m - 1.0;
    let z = f * f;
    let p = 7.037_683_6e-2;
    let p = p * f - 1.151_461e-1;
    let p = p * f + 1.167_699_9e-1;
    let p = p * f - 1.242_014_1e-1;
    let p = p * f + 1.424_932_3e-1;
    let p = p * f - 1.666_805_8e-1;
    let p = p * f + 2.000_071_5e-1;
    let p = p * f - 2.499_999_4e-1;
    let p = p * f + 0.333_333_33;
    let ef = e as f32;
    let y = f * z * p + ef * -2.121_944_4e-4 - 0.5 * z;
    f + y + ef * 0.693_359_4
}

/// `max(exp(y) − 1, 0)`, branch-free (see [`fast_ln_1p`]): Cephes' `expf` polynomial with a
/// round-to-nearest by the 1.5·2^23 trick. Absolute error ≤ 1e-6·max(1, e^y) against
/// `f32::exp_m1` on [−20, 10] (tested).
#[inline]
pub fn fast_exp_m1_relu(y: f32) -> f32 {
    (fast_exp(y) - 1.0).max(0.0)
}

/// `exp(y)`, branch-free, for `y` clamped to [−87, 88] (the polynomial of
/// [`fast_exp_m1_relu`]; relative error ≤ 2e-7, tested).
#[inline]
pub fn fast_exp(y: f32) -> f32 {
    let y = y.clamp(-87.0, 88.0);
    let t = y * std::f32::consts::LOG2_E;
    let n = (t + 12_582_912.0) - 12_582_912.0;
    let g = y - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = 1.987_569_1e-4;
    let p = p * g + 1.398_2e-3;
    let p = p * g + 8.333_452e-3;
    let p = p * g + 4.166_579_6e-2;
    let p = p * g + 1.666_666_5e-1;
    let p = p * g + 0.5;
    (p * g * g + g + 1.0) * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

/// Inverse transform: network output (N×3×H×W) → linear radiance; `x` is the network's input
/// batch (its albedo channels untouched by the transform), read by [`Transform::Demod`].
pub fn transform_out(cfg: &ModelConfig, y: &Tensor, x: &Tensor) -> Result<Tensor> {
    match cfg.transform {
        Transform::Log1p => y.exp()?.affine(1.0, -1.0)?.relu(),
        Transform::None => y.relu(),
        Transform::Demod => {
            let a = cfg
                .albedo_channel()
                .ok_or_else(|| candle_core::Error::Msg(cfg.check_transform().unwrap_err()))?;
            let albedo = x
                .narrow(1, a, 3)?
                .relu()?
                .affine(1.0, f64::from(DEMOD_EPS))?;
            y.exp()?.affine(1.0, -1.0)?.relu()?.mul(&albedo)
        }
    }
}

struct ConvBn {
    conv: Conv2d,
    bn: BatchNorm,
}

impl ConvBn {
    fn new(cin: usize, cout: usize, vb: &VarBuilder, conv: &str, bn: &str) -> Result<Self> {
        let cfg = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        Ok(ConvBn {
            conv: candle_nn::conv2d_no_bias(cin, cout, 3, cfg, vb.pp(conv))?,
            bn: candle_nn::batch_norm(cout, BN_EPS, vb.pp(bn))?,
        })
    }
    fn forward_t(&self, x: &Tensor, train: bool, k: Kernels) -> Result<Tensor> {
        match k {
            Kernels::Candle => self.bn.forward_t(&self.conv.forward(x)?, train)?.relu(),
            Kernels::Fast => self.bn_relu(fastconv::conv3x3(x, self.conv.weight())?, train),
        }
    }

    /// `forward_t(cat([a, b], 1))`; the fast kernels never build the concatenation.
    fn forward_cat_t(&self, a: &Tensor, b: &Tensor, train: bool, k: Kernels) -> Result<Tensor> {
        match k {
            Kernels::Candle => self.forward_t(&Tensor::cat(&[a, b], 1)?, train, k),
            Kernels::Fast => self.bn_relu(fastconv::conv3x3_cat(a, b, self.conv.weight())?, train),
        }
    }

    /// The running-statistics update of a training step, as candle / PyTorch: momentum 0.1,
    /// unbiased variance (`m` values per channel).
    fn update_running(&self, mean: &[f64], var: &[f64], m: f64) -> Result<()> {
        let (rm, rv) = (self.bn.running_mean(), self.bn.running_var());
        let dev = rm.device();
        let mean = Tensor::new(mean, dev)?.to_dtype(rm.dtype())?;
        let var = Tensor::new(var, dev)?.to_dtype(rv.dtype())?;
        let nm = ((rm * (1.0 - BN_MOMENTUM))? + (mean * BN_MOMENTUM)?)?;
        let nv = ((rv * (1.0 - BN_MOMENTUM))? + (var * (BN_MOMENTUM * m / (m - 1.0)))?)?;
        candle_core::Var::from_tensor(rm)?.set(&nm)?;
        candle_core::Var::from_tensor(rv)?.set(&nv)?;
        Ok(())
    }

    /// Batch norm (batch statistics and a running-statistics update in training, running
    /// statistics in evaluation) + ReLU with lightspeed's kernels.
    fn bn_relu(&self, y: Tensor, train: bool) -> Result<Tensor> {
        let (gamma, beta) = self.bn.weight_and_bias().expect("affine batch norm");
        let (rm, rv) = (self.bn.running_mean(), self.bn.running_var());
        if train {
            let (out, mean, var) = fastconv::bn_relu_train(&y, gamma, beta, BN_EPS)?;
            self.update_running(&mean, &var, (y.elem_count() / mean.len()) as f64)?;
            Ok(out)
        } else {
            let scale = (gamma / (rv + BN_EPS)?.sqrt()?)?;
            let shift = (beta - (rm * &scale)?)?;
            let c = scale.dim(0)?;
            y.broadcast_mul(&scale.reshape((1, c, 1, 1))?)?
                .broadcast_add(&shift.reshape((1, c, 1, 1))?)?
                .relu()
        }
    }
}

/// Batch-norm epsilon and running-statistics momentum (PyTorch's defaults).
pub const BN_EPS: f64 = 1e-5;
pub const BN_MOMENTUM: f64 = 0.1;

struct Level {
    a: ConvBn,
    b: ConvBn,
}

struct Up {
    up: ConvTranspose2d,
    conv: ConvBn,
}

/// The UNet of the published design.
pub struct UNet {
    pub config: ModelConfig,
    pub kernels: Kernels,
    enc: Vec<Level>,
    mid: Level,
    dec: Vec<Up>,
    head: Conv2d,
}

/// 2×2 max-pool, stride 2: lightspeed's op for f32 / f64 (see [`fastconv::max_pool2x2`]),
/// reshape + max for other dtypes. candle 0.11's `max_pool2d` backward returns 1/k² of the
/// true gradient, so it is not used (see tests/gradcheck.rs).
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    if matches!(x.dtype(), DType::F32 | DType::F64) {
        return fastconv::max_pool2x2(x);
    }
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h / 2, 2, w / 2, 2))?.max(5)?.max(3)
}

impl UNet {
    pub fn new(config: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let cin = config.in_channels();
        if cin == 0 {
            candle_core::bail!("model config has no valid features: '{}'", config.features);
        }
        config.check_head().map_err(candle_core::Error::Msg)?;
        let w = |i: usize| config.width << i;
        let mut enc = vec![];
        let mut prev = cin;
        for i in 0..config.depth {
            let v = vb.pp(format!("enc{i}"));
            enc.push(Level {
                a: ConvBn::new(prev, w(i), &v, "conv1", "bn1")?,
                b: ConvBn::new(w(i), w(i), &v, "conv2", "bn2")?,
            });
            prev = w(i);
        }
        let mw = w(config.depth);
        let v = vb.pp("mid");
        let mid = Level {
            a: ConvBn::new(prev, mw, &v, "conv1", "bn1")?,
            b: ConvBn::new(mw, mw, &v, "conv2", "bn2")?,
        };
        let mut dec = vec![];
        for i in 0..config.depth {
            let v = vb.pp(format!("dec{i}"));
            let up_cfg = ConvTranspose2dConfig {
                stride: 2,
                ..Default::default()
            };
            dec.push(Up {
                up: candle_nn::conv_transpose2d(w(i + 1), w(i), 2, up_cfg, v.pp("up"))?,
                conv: ConvBn::new(2 * w(i), w(i), &v, "conv", "bn")?,
            });
        }
        let hc = config.head_channels();
        let head = candle_nn::conv2d(w(0), hc, 1, Default::default(), vb.pp("head"))?;
        Ok(UNet {
            config: config.clone(),
            kernels: Kernels::Fast,
            enc,
            mid,
            dec,
            head,
        })
    }

    /// The inference form: each batch norm folded into its convolution with candle-nn's
    /// `Conv2d::absorb_bn` (running statistics, as in evaluation mode).
    pub fn fold(&self) -> Result<folded::FoldedUNet> {
        let mut p = std::collections::BTreeMap::new();
        let mut put_cb = |name: String, cb: &ConvBn| -> Result<()> {
            let c = cb.conv.absorb_bn(&cb.bn)?;
            let bias = c.bias().expect("absorb_bn sets a bias").clone();
            p.insert(name, (c.weight().clone(), bias));
            Ok(())
        };
        for (i, l) in self.enc.iter().enumerate() {
            put_cb(format!("enc{i}.conv1"), &l.a)?;
            put_cb(format!("enc{i}.conv2"), &l.b)?;
        }
        put_cb("mid.conv1".into(), &self.mid.a)?;
        put_cb("mid.conv2".into(), &self.mid.b)?;
        for (i, d) in self.dec.iter().enumerate() {
            put_cb(format!("dec{i}.conv"), &d.conv)?;
        }
        for (i, d) in self.dec.iter().enumerate() {
            let w = d.up.weight().clone();
            let b = match d.up.bias() {
                Some(b) => b.clone(),
                None => Tensor::zeros(w.dim(1)?, w.dtype(), w.device())?,
            };
            p.insert(format!("dec{i}.up"), (w, b));
        }
        let hb = match self.head.bias() {
            Some(b) => b.clone(),
            None => {
                let w = self.head.weight();
                Tensor::zeros(w.dim(0)?, w.dtype(), w.device())?
            }
        };
        p.insert("head".into(), (self.head.weight().clone(), hb));
        folded::FoldedUNet::new(self.config.clone(), p)
    }

    /// Input N×C×H×W (transformed features) → N×3×H×W (transformed radiance). A kernel head
    /// runs [`kernel_head::apply`] in evaluation and [`kernel_head::reference`] (candle ops,
    /// differentiable) in training mode.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.forward_head(x, train)?;
        match self.config.head {
            Head::Direct => Ok(y),
            Head::Kernel if train || self.kernels == Kernels::Candle => {
                kernel_head::reference(&self.config, &y, x)
            }
            Head::Kernel => kernel_head::apply(&self.config, &y, x),
        }
    }

    /// The network up to its last 1×1 convolution: N×[`ModelConfig::head_channels`]×H×W.
    fn forward_head(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let k = self.kernels;
        let mut skips = vec![];
        let mut h = x.clone();
        for l in &self.enc {
            h = l.b.forward_t(&l.a.forward_t(&h, train, k)?, train, k)?;
            skips.push(h.clone());
            h = max_pool2x2(&h)?;
        }
        h = self
            .mid
            .b
            .forward_t(&self.mid.a.forward_t(&h, train, k)?, train, k)?;
        for (i, d) in self.dec.iter().enumerate().rev() {
            let up = match k {
                Kernels::Fast => fastconv::conv_transpose2x2(&h, d.up.weight(), d.up.bias())?,
                Kernels::Candle => d.up.forward(&h)?,
            };
            h = d.conv.forward_cat_t(&up, &skips[i], train, k)?;
        }
        match k {
            Kernels::Fast => fastconv::conv1x1(&h, self.head.weight(), self.head.bias()),
            Kernels::Candle => self.head.forward(&h),
        }
    }
}

/// Seeded initialisation of every variable, so that training is deterministic for a seed:
/// convolutions He-uniform (`±sqrt(6/fan_in)`; the 1×1 head `±1/sqrt(fan_in)`), biases 0,
/// batch norm scale 1, shift 0, running mean 0, running variance 1.
pub fn init_vars(varmap: &candle_nn::VarMap, seed: u64) -> Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let dev = var.device();
        let is_bn = name.contains(".bn");
        let values: Vec<f32> =
            if name.ends_with("running_var") || (is_bn && name.ends_with(".weight")) {
                vec![1.0; n]
            } else if name.ends_with("running_mean") || name.ends_with(".bias") {
                vec![0.0; n]
            } else {
                let dims = shape.dims();
                // conv: (out, in, k, k); conv-transpose: (in, out, k, k); fan_in = inputs per output
                let fan_in = if name.contains(".up.") {
                    dims[0]
                } else {
                    dims[1]
                } * dims[2]
                    * dims[3];
                let bound = if name.starts_with("head") {
                    (1.0 / fan_in as f64).sqrt()
                } else {
                    (6.0 / fan_in as f64).sqrt()
                } as f32;
                (0..n).map(|_| rng.random_range(-bound..bound)).collect()
            };
        var.set(&Tensor::from_vec(values, shape, dev)?.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// A freshly initialised model and its variables.
pub fn build(
    config: &ModelConfig,
    seed: u64,
    dtype: DType,
    dev: &Device,
) -> Result<(UNet, candle_nn::VarMap)> {
    let varmap = candle_nn::VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, dtype, dev);
    let model = UNet::new(config, vb)?;
    init_vars(&varmap, seed)?;
    Ok((model, varmap))
}

/// Multiply-accumulates per pixel ×2 = FLOPs per output pixel of a forward pass.
pub fn flops_per_pixel(config: &ModelConfig) -> f64 {
    let w = |i: usize| (config.width << i) as f64;
    let cin = config.in_channels() as f64;
    let mut total = 0.0;
    let mut prev = cin;
    for i in 0..config.depth {
        let area = 1.0 / 4f64.powi(i as i32);
        total += area * 9.0 * (prev * w(i) + w(i) * w(i));
        total += area * 9.0 * 2.0 * w(i) * w(i); // decoder conv 3×3, 2w → w
        total += area * w(i + 1) * w(i); // transpose conv: 4 outputs per input pixel, /4 area
        prev = w(i);
    }
    let area = 1.0 / 4f64.powi(config.depth as i32);
    let mw = w(config.depth);
    total += area * 9.0 * (prev * mw + mw * mw);
    total += w(0) * config.head_channels() as f64;
    if config.head == Head::Kernel {
        // the weighted sum of k² shifted copies of 3 channels (softmax, exp and log not counted)
        total += 3.0 * config.head_channels() as f64;
    }
    2.0 * total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_transforms_match_libm() {
        // ln(1 + x) on [0, 1e4], dense near 0 and log-spaced above
        let mut worst: f32 = 0.0;
        for i in 0..200_000 {
            let x = if i < 100_000 {
                i as f32 * 1e-5
            } else {
                10f32.powf((i - 100_000) as f32 / 100_000.0 * 4.0)
            };
            worst = worst.max((fast_ln_1p(x) - x.ln_1p()).abs());
        }
        assert!(worst <= 1e-6, "ln_1p: max abs error {worst}");
        assert_eq!(fast_ln_1p(0.0), 0.0);
        // max(exp(y) − 1, 0) on [−20, 10]
        let mut worst: f32 = 0.0;
        for i in 0..300_001 {
            let y = -20.0 + i as f32 * 1e-4;
            let want = y.exp_m1().max(0.0);
            worst = worst.max((fast_exp_m1_relu(y) - want).abs() / want.max(1.0));
        }
        assert!(worst <= 1e-6, "exp_m1: max error {worst}");
        // round trip over the radiance range
        for &v in &[0.0f32, 1e-4, 0.5, 1.0, 7.3, 255.9] {
            let r = fast_exp_m1_relu(fast_ln_1p(v));
            assert!((r - v).abs() <= 1e-5 * v.max(1.0), "{v} -> {r}");
        }
    }
}
