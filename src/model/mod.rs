//! The UNet and its configuration.
//!
//! Encoder level `i` (width `w_i`, by default `w·2^i`, or the config's `widths` table): 2 ×
//! (conv 3×3 → batch norm → ReLU), then 2×2 max-pool.
//! Bottleneck: the same block without pooling at width `w_depth` (by default twice the deepest).
//! Decoder level `i`: ConvTranspose 2×2 stride 2 to width `w_i`, concatenate the encoder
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

pub mod arch;
pub mod detail;
pub mod folded;
pub mod kernel_head;
pub mod pooled_head;
pub mod recurrent;
pub mod tape;
pub mod transform;

pub use transform::{
    fast_exp, fast_exp_m1_relu, fast_ln_1p, transform_in, transform_input, transform_out,
    transform_out_value,
};

/// Which convolution kernels the model runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kernels {
    /// lightspeed's matmul-based convolutions (`crate::kernels`), the default.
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

/// How the kernel head's coarse scales are filtered (see [`kernel_head`]).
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
pub enum Pyramid {
    /// Every scale at full resolution: scale s is K×K taps 2^s·D px apart on level s of an
    /// à-trous pyramid of the frame, one softmax over all S·K² taps.
    #[default]
    Atrous,
    /// Scale s at 1/2^s resolution: the frame average-pooled by 2^s, filtered by its own K×K
    /// taps (their logits average-pooled alike, a softmax per scale), upsampled back by
    /// bilinear doublings and blended by a per-pixel softmax over the S scales (Vogels et al.
    /// 2018). The coarse scales cost a quarter, a sixteenth, … of the full-resolution one.
    Pooled,
}

impl Pyramid {
    fn is_atrous(&self) -> bool {
        *self == Pyramid::Atrous
    }
}

/// `skip_serializing_if` of the head fields: a field at its [`ModelConfig::default`] value is
/// not written, so a direct-head config serialises exactly as before the head fields existed.
fn is_default_kernel_size(k: &usize) -> bool {
    *k == ModelConfig::default().kernel_size
}
fn is_default_kernel_dilation(d: &usize) -> bool {
    *d == ModelConfig::default().kernel_dilation
}
fn is_default_kernel_scales(s: &usize) -> bool {
    *s == ModelConfig::default().kernel_scales
}

/// Most channels of one level.
pub const MAX_WIDTH: usize = 1024;

/// The deepest UNet accepted (a 64×64 frame is 4×4 at its bottleneck).
pub const MAX_DEPTH: usize = 4;

/// Everything needed to rebuild a model and feed it: saved as `config.json` next to the
/// weights, copied into the ONNX metadata by export, read back by every later stage.
///
/// [`ModelConfig::default`] is the one source of the architecture's defaults: `train`'s flags,
/// a study plan's runs (which embed this struct) and a file that leaves a field out all take
/// them from there. The head fields are written only when they differ from their defaults, so a
/// direct-head config serialises exactly as before they existed (and older files read as
/// direct).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct ModelConfig {
    /// Encoder levels (1..=[`MAX_DEPTH`]).
    pub depth: usize,
    /// Base width: channels of the first encoder level (level `i` has `width · 2^i` unless
    /// `widths` says otherwise).
    pub width: usize,
    /// Per-level widths, levels 0..=depth (the last is the bottleneck's), e.g. `[8, 16, 32,
    /// 64]` for depth 3: thin at full resolution, wide where pixels are few. Empty = the
    /// doubling table. When given, its first entry is `width` (checked), and it is written
    /// to the config only then, so older configs read and write as before.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub widths: Vec<usize>,
    /// Input features, in channel order (see `data::features`), parsed once when the config
    /// is read (serialised as the comma-separated names).
    pub features: FeatureList,
    pub transform: Transform,
    #[serde(skip_serializing_if = "Head::is_direct")]
    pub head: Head,
    /// Kernel head: taps per side (odd, 3..=[`kernel_head::MAX_KERNEL_SIZE`]).
    #[serde(skip_serializing_if = "is_default_kernel_size")]
    pub kernel_size: usize,
    /// Kernel head: pixels between taps (1..=[`kernel_head::MAX_KERNEL_DILATION`]); the
    /// kernel spans `(size − 1) · dilation + 1` pixels.
    #[serde(skip_serializing_if = "is_default_kernel_dilation")]
    pub kernel_dilation: usize,
    /// Kernel head: 1, or 2 for a second, coarse set of k² taps (twice the spacing) on a
    /// tent-blurred copy of the frame, one softmax over both (see [`kernel_head`]).
    #[serde(skip_serializing_if = "is_default_kernel_scales")]
    pub kernel_scales: usize,
    /// Kernel head with 2 or more scales: filtered at full resolution on an à-trous pyramid, or
    /// each at its own reduced resolution and blended (see [`Pyramid`]).
    #[serde(skip_serializing_if = "Pyramid::is_atrous")]
    pub kernel_pyramid: Pyramid,
    /// A recurrent model (see [`recurrent`]): four more input channels after the features
    /// (the previous output warped into this frame and its validity mask) and one more head
    /// logit, the per-pixel weight of that history in the output. Written only when set.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub recurrent: bool,
    /// The albedo's detail put back after the kernel head (see [`detail`]): the head's
    /// kernels also filter the albedo, and one more logit per pixel weighs the ratio of the
    /// albedo to its filtered self into the output. Written only when set.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub albedo_detail: bool,
    /// No convolutions at full resolution (see [`arch`]): a 2×2 stride-2 stem takes the
    /// features to level 1, and the head is a 2×2 stride-2 transposed convolution back to
    /// full resolution, where only the kernel head's filter runs. Written only when set.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub stem: bool,
}

impl Default for ModelConfig {
    /// `lightspeed train`'s defaults.
    fn default() -> Self {
        ModelConfig {
            depth: 1,
            width: 16,
            widths: vec![],
            features: FeatureList::default_list(),
            transform: Transform::Log1p,
            head: Head::Direct,
            kernel_size: 5,
            kernel_dilation: 1,
            kernel_scales: 1,
            kernel_pyramid: Pyramid::Atrous,
            recurrent: false,
            albedo_detail: false,
            stem: false,
        }
    }
}

impl ModelConfig {
    /// The `lightspeed train` flags that build this architecture, e.g. `--depth 1 --width 32
    /// --features rgb,albedo --transform log1p --head kernel --kernel-size 9
    /// --kernel-dilation 1 --kernel-scales 1` (said by `train --init` when the flags do not
    /// match).
    pub fn train_flags(&self) -> String {
        use clap::ValueEnum;
        let name = |v: Option<clap::builder::PossibleValue>| {
            v.map(|v| v.get_name().to_string()).unwrap_or_default()
        };
        let width = if self.widths.is_empty() {
            format!("--width {}", self.width)
        } else {
            format!("--widths {}", self.widths_label())
        };
        let pyramid = if self.kernel_pyramid.is_atrous() {
            String::new()
        } else {
            format!(
                " --kernel-pyramid {}",
                name(self.kernel_pyramid.to_possible_value())
            )
        };
        format!(
            "--depth {} {width} --features {} --transform {} --head {} --kernel-size {} \
             --kernel-dilation {} --kernel-scales {}{pyramid}{}{}{}",
            self.depth,
            self.features,
            name(self.transform.to_possible_value()),
            name(self.head.to_possible_value()),
            self.kernel_size,
            self.kernel_dilation,
            self.kernel_scales,
            if self.recurrent { " --recurrent" } else { "" },
            if self.albedo_detail {
                " --albedo-detail"
            } else {
                ""
            },
            if self.stem { " --stem" } else { "" }
        )
    }

    /// Channels of the last 1×1 convolution: 3 (direct), `kernel_scales · kernel_size²`
    /// (kernel), plus `kernel_scales` blend logits for the pooled pyramid.
    pub fn head_channels(&self) -> usize {
        let blend = usize::from(self.recurrent) + usize::from(self.albedo_detail);
        blend
            + match self.head {
                Head::Direct => 3,
                Head::Kernel => kernel_head::logits_per_pixel(self),
            }
    }
    /// The head in words, as the ONNX metadata and `export-onnx` say it: `direct`, or e.g.
    /// `kernel 5x5 dilation 1, 4 scales pooled`.
    pub fn head_label(&self) -> String {
        let head: String = match self.head {
            Head::Direct => "direct".into(),
            Head::Kernel => format!(
                "kernel {k}x{k} dilation {}{}",
                self.kernel_dilation,
                match (self.kernel_scales, self.kernel_pyramid) {
                    (1, _) => String::new(),
                    (s, Pyramid::Atrous) => format!(", {s} scales"),
                    (s, Pyramid::Pooled) => format!(", {s} scales pooled"),
                },
                k = self.kernel_size
            ),
        };
        head + if self.recurrent { ", recurrent" } else { "" }
            + if self.albedo_detail {
                ", albedo detail"
            } else {
                ""
            }
            + if self.stem { ", stem" } else { "" }
    }
    /// Channels of level `i` (0 = full resolution, `depth` = the bottleneck).
    pub fn level_width(&self, i: usize) -> usize {
        self.widths.get(i).copied().unwrap_or(self.width << i)
    }
    /// The width table as `train --widths` takes it: `8,16,32,64` (the doubling table
    /// written out when `widths` is empty).
    pub fn widths_label(&self) -> String {
        (0..=self.depth)
            .map(|i| self.level_width(i).to_string())
            .collect::<Vec<_>>()
            .join(",")
    }
    pub fn feature_list(&self) -> FeatureList {
        self.features.clone()
    }
    /// Input channels: the features', and for a recurrent model
    /// [`recurrent::EXTRA_CHANNELS`] more.
    pub fn in_channels(&self) -> usize {
        self.features.channels()
            + if self.recurrent {
                recurrent::EXTRA_CHANNELS
            } else {
                0
            }
    }
    /// The channels the input transform applies to, each with its colour (0 = R): the `rgb`
    /// feature's and a recurrent model's warped previous output.
    pub fn transformed_channels(&self) -> Vec<(usize, usize)> {
        let mut v: Vec<(usize, usize)> = self
            .radiance_channels()
            .into_iter()
            .enumerate()
            .map(|(k, c)| (c, k % 3))
            .collect();
        if self.recurrent {
            let p0 = recurrent::prev_channel(self);
            v.extend((0..3).map(|k| (p0 + k, k)));
        }
        v
    }
    /// Indices of the input channels that carry radiance (the `rgb` feature), which the
    /// transform applies to.
    pub fn radiance_channels(&self) -> Vec<usize> {
        let mut out = vec![];
        let mut c = 0;
        for &f in &self.features.0 {
            if f == crate::data::Feature::Rgb {
                out.extend(c..c + 3);
            }
            c += f.channels();
        }
        out
    }
    /// First channel of the `albedo` feature (3 channels, R, G, B), if the list has it.
    pub fn albedo_channel(&self) -> Option<usize> {
        let mut c = 0;
        for &f in &self.features.0 {
            if f == crate::data::Feature::Albedo {
                return Some(c);
            }
            c += f.channels();
        }
        None
    }
    /// Every field in range, checked whenever a config is read from a file (config.json, ONNX
    /// metadata): depth 1..=[`MAX_DEPTH`], width 1..=1024, a feature list that parses, a transform its
    /// features can feed. A depth of 40 would otherwise allocate until the process dies.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(1..=MAX_DEPTH).contains(&self.depth) {
            return Err(format!("depth must be 1..={MAX_DEPTH}, got {}", self.depth));
        }
        if !(1..=MAX_WIDTH).contains(&self.width) {
            return Err(format!("width must be 1..={MAX_WIDTH}, got {}", self.width));
        }
        self.check_widths()?;
        self.check_transform()?;
        self.check_head()
    }
    /// A width table that does not fit the depth (it needs `depth + 1` entries, the last the
    /// bottleneck's), an entry outside 1..=[`MAX_WIDTH`], or a first entry that is not
    /// `width`.
    pub fn check_widths(&self) -> std::result::Result<(), String> {
        if self.widths.is_empty() {
            return Ok(());
        }
        if self.widths.len() != self.depth + 1 {
            return Err(format!(
                "widths {:?} has {} entries; depth {} needs {} (levels 0..={}, the last is the \
                 bottleneck)",
                self.widths,
                self.widths.len(),
                self.depth,
                self.depth + 1,
                self.depth
            ));
        }
        if let Some(w) = self.widths.iter().find(|w| !(1..=MAX_WIDTH).contains(*w)) {
            return Err(format!(
                "widths {:?}: every entry must be 1..={MAX_WIDTH}, got {w}",
                self.widths
            ));
        }
        if self.widths[0] != self.width {
            return Err(format!(
                "widths {:?} starts at {} but width is {} (give one or make them agree)",
                self.widths, self.widths[0], self.width
            ));
        }
        Ok(())
    }
    /// A kernel size that is even, under 3 or over [`kernel_head::MAX_KERNEL_SIZE`], a
    /// dilation outside 1..=[`kernel_head::MAX_KERNEL_DILATION`], scales outside
    /// 1..=[`kernel_head::MAX_KERNEL_SCALES`], or a kernel head without the `rgb` feature it
    /// averages.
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
        if !(1..=kernel_head::MAX_KERNEL_SCALES).contains(&self.kernel_scales) {
            return Err(format!(
                "kernel scales must be 1..={}, got {}",
                kernel_head::MAX_KERNEL_SCALES,
                self.kernel_scales
            ));
        }
        if self.kernel_pyramid == Pyramid::Pooled {
            if self.kernel_scales < 2 {
                return Err(format!(
                    "kernel pyramid 'pooled' blends scales: it needs kernel scales 2..={}, got {}",
                    kernel_head::MAX_KERNEL_SCALES,
                    self.kernel_scales
                ));
            }
            if self.kernel_scales > self.depth + 1 {
                return Err(format!(
                    "kernel pyramid 'pooled' filters scale s at 1/2^s resolution, so its {} \
                     scales need a frame that halves {} times: depth must be at least {} (got {})",
                    self.kernel_scales,
                    self.kernel_scales - 1,
                    self.kernel_scales - 1,
                    self.depth
                ));
            }
        }
        if self.recurrent && self.head != Head::Kernel {
            return Err(
                "a recurrent model blends its kernel head's output with the history: \
                        it needs --head kernel"
                    .into(),
            );
        }
        if self.albedo_detail {
            if self.head != Head::Kernel || self.kernel_pyramid != Pyramid::Pooled {
                return Err(
                    "the albedo detail re-weighs the pooled kernel head's output: it \
                            needs --head kernel --kernel-pyramid pooled"
                        .into(),
                );
            }
            if self.albedo_channel().is_none() {
                return Err(format!(
                    "the albedo detail needs the albedo: the features must include albedo \
                     (got '{}')",
                    self.features
                ));
            }
            if self.recurrent || self.transform == Transform::Demod {
                return Err(
                    "the albedo detail is for per-frame models with the log1p or none \
                            transform (demod already filters the albedo's quotient): drop \
                            --recurrent / --transform demod"
                        .into(),
                );
            }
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
            Kernels::Fast => self.bn_relu(crate::kernels::conv3x3(x, self.conv.weight())?, train),
        }
    }

    /// `forward_t(cat([a, b], 1))`; the fast kernels never build the concatenation.
    fn forward_cat_t(&self, a: &Tensor, b: &Tensor, train: bool, k: Kernels) -> Result<Tensor> {
        match k {
            Kernels::Candle => self.forward_t(&Tensor::cat(&[a, b], 1)?, train, k),
            Kernels::Fast => self.bn_relu(
                crate::kernels::conv3x3_cat(a, b, self.conv.weight())?,
                train,
            ),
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
            let (out, mean, var) = crate::kernels::bn_relu_train(&y, gamma, beta, BN_EPS)?;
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

/// One layer's trainable parts, at the same index as its row of [`arch::layers`].
enum Block {
    Conv(ConvBn),
    /// A transposed convolution: a decoder level's, or the head of a model with a stem.
    Up(ConvTranspose2d),
    Head(Conv2d),
    /// The 2×2 stride-2 stem.
    Stem(Conv2d),
}

/// The UNet of the published design: the blocks of [`arch::layers`], in its order.
pub struct UNet {
    pub config: ModelConfig,
    pub kernels: Kernels,
    arch: Vec<arch::Layer>,
    blocks: Vec<Block>,
}

/// 2×2 max-pool, stride 2: lightspeed's op for f32 / f64 (see [`crate::kernels::max_pool2x2`]),
/// reshape + max for other dtypes. candle 0.11's `max_pool2d` backward returns 1/k² of the
/// true gradient, so it is not used (see tests/gradcheck.rs).
pub fn max_pool2x2(x: &Tensor) -> Result<Tensor> {
    if matches!(x.dtype(), DType::F32 | DType::F64) {
        return crate::kernels::max_pool2x2(x);
    }
    let (n, c, h, w) = x.dims4()?;
    x.reshape((n, c, h / 2, 2, w / 2, 2))?.max(5)?.max(3)
}

impl UNet {
    pub fn new(config: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        config.check_head().map_err(candle_core::Error::Msg)?;
        let arch = arch::layers(config);
        let mut blocks = vec![];
        for l in &arch {
            blocks.push(match l.kind {
                arch::LayerKind::Conv3x3Relu => {
                    let bn = l.bn_name().expect("a 3x3 conv has a batch norm");
                    Block::Conv(ConvBn::new(l.cin, l.cout, &vb, &l.name, &bn)?)
                }
                arch::LayerKind::Up2x2 | arch::LayerKind::HeadUp2x2 => {
                    let cfg = ConvTranspose2dConfig {
                        stride: 2,
                        ..Default::default()
                    };
                    Block::Up(candle_nn::conv_transpose2d(
                        l.cin,
                        l.cout,
                        2,
                        cfg,
                        vb.pp(&l.name),
                    )?)
                }
                arch::LayerKind::Head => Block::Head(candle_nn::conv2d(
                    l.cin,
                    l.cout,
                    1,
                    Default::default(),
                    vb.pp(&l.name),
                )?),
                arch::LayerKind::Stem2x2 => {
                    let cfg = Conv2dConfig {
                        stride: 2,
                        ..Default::default()
                    };
                    Block::Stem(candle_nn::conv2d(l.cin, l.cout, 2, cfg, vb.pp(&l.name))?)
                }
            });
        }
        Ok(UNet {
            config: config.clone(),
            kernels: Kernels::Fast,
            arch,
            blocks,
        })
    }

    /// The weight of the last layer (the 1×1 head, or a stem model's transposed one).
    fn head_weight(&self) -> &Tensor {
        match self.blocks.last() {
            Some(Block::Head(h)) => h.weight(),
            Some(Block::Up(u)) => u.weight(),
            _ => unreachable!("the table ends with the head"),
        }
    }

    /// The inference form: each batch norm folded into its convolution with candle-nn's
    /// `Conv2d::absorb_bn` (running statistics, as in evaluation mode).
    pub fn fold(&self) -> Result<folded::FoldedUNet> {
        let mut p = std::collections::BTreeMap::new();
        let with_bias = |w: &Tensor, b: Option<&Tensor>, co: usize| -> Result<(Tensor, Tensor)> {
            let b = match b {
                Some(b) => b.clone(),
                None => Tensor::zeros(co, w.dtype(), w.device())?,
            };
            Ok((w.clone(), b))
        };
        for (l, b) in self.arch.iter().zip(&self.blocks) {
            let wb = match b {
                Block::Conv(cb) => {
                    let c = cb.conv.absorb_bn(&cb.bn)?;
                    let bias = c.bias().expect("absorb_bn sets a bias").clone();
                    (c.weight().clone(), bias)
                }
                Block::Up(u) => with_bias(u.weight(), u.bias(), l.cout)?,
                Block::Head(h) | Block::Stem(h) => with_bias(h.weight(), h.bias(), l.cout)?,
            };
            p.insert(l.name.clone(), wb);
        }
        folded::FoldedUNet::new(self.config.clone(), p)
    }

    /// Input N×C×H×W (transformed features) → N×3×H×W (transformed radiance). A kernel head
    /// runs [`kernel_head::apply`] in evaluation and [`kernel_head::reference`] (candle ops,
    /// differentiable) in training mode.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = self.forward_head(x, train)?;
        let cfg = &self.config;
        if cfg.albedo_detail {
            let reference = train || self.kernels == Kernels::Candle;
            return detail::head_then_detail(cfg, &y, x, reference, |l| {
                if reference {
                    kernel_head::reference(cfg, l, x)
                } else {
                    kernel_head::apply(cfg, l, x)
                }
            });
        }
        recurrent::head_then_blend(cfg, &y, x, |y| match cfg.head {
            Head::Direct => Ok(y.clone()),
            Head::Kernel if train || self.kernels == Kernels::Candle => {
                kernel_head::reference(cfg, y, x)
            }
            Head::Kernel => kernel_head::apply(cfg, y, x),
        })
    }

    /// The network up to its last 1×1 convolution: N×[`ModelConfig::head_channels`]×H×W.
    fn forward_head(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let k = self.kernels;
        arch::walk(&self.arch, x.clone(), |step| match step {
            arch::Step::Pool { input, .. } => max_pool2x2(&input),
            arch::Step::Layer {
                k: i, input, skip, ..
            } => match (&self.blocks[i], skip) {
                (Block::Conv(cb), Some(skip)) => cb.forward_cat_t(&input, &skip, train, k),
                (Block::Conv(cb), None) => cb.forward_t(&input, train, k),
                (Block::Up(u), _) => match k {
                    Kernels::Fast => {
                        crate::kernels::conv_transpose2x2(&input, u.weight(), u.bias())
                    }
                    Kernels::Candle => u.forward(&input),
                },
                (Block::Head(hd), _) => match k {
                    Kernels::Fast => crate::kernels::conv1x1(&input, hd.weight(), hd.bias()),
                    Kernels::Candle => hd.forward(&input),
                },
                (Block::Stem(st), _) => match k {
                    Kernels::Fast => {
                        crate::kernels::conv2x2_stride2(&input, st.weight(), st.bias())
                    }
                    Kernels::Candle => st.forward(&input),
                },
            },
        })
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
                let fan_in = if name.starts_with("head") && dims[2] == 2 {
                    // a stem model's transposed head: each output reads one tap of each input
                    dims[0]
                } else if name.contains(".up.") {
                    dims[0] * dims[2] * dims[3]
                } else {
                    dims[1] * dims[2] * dims[3]
                };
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

pub use arch::flops_per_pixel;
