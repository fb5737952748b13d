//! Training: the two-phase schedule (phase 1 α·L1 + (1−α)·HFEN, phase 2 L2) with Adam, on the
//! train split only; validation PSNR after every epoch; the test split only in the final report.
//!
//! The output folder's files and their readers are in [`crate::checkpoint`] (export and
//! inference read a training folder there, not here).

pub mod adam;
pub mod augment;
pub mod loss;
pub mod plot;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;

pub use crate::checkpoint::Report;
use crate::checkpoint::{
    check_finite, save_json, save_tensors, CHECKPOINT, CONFIG, LOG, REPORT, STATE, TRAIN_CONFIG,
    WEIGHTS,
};
use crate::data::{Dataset, Split};
use crate::error::UsageError;
use crate::metrics::mean_psnr;
use crate::model::{self, transform_out, ModelConfig, UNet};

/// Everything that defines a training run; saved as `train_config.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    pub data: PathBuf,
    pub model: ModelConfig,
    pub alpha: f64,
    /// Weight of 1 − SSIM in the phase-1 loss (absent in older configs: 0, none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ssim_weight: f64,
    pub epochs_phase1: usize,
    pub epochs_phase2: usize,
    pub lr: f64,
    pub batch: usize,
    pub seed: u64,
    /// Use at most this many training views, spread evenly over the split (0 = all).
    pub max_train_views: usize,
    /// Training-time augmentation (absent in older configs: none).
    #[serde(default)]
    pub augment: augment::Augment,
    /// Learning-rate schedule (absent in older configs: constant, the published one).
    #[serde(default, skip_serializing_if = "LrDecay::is_constant")]
    pub lr_decay: LrDecay,
    /// Weight of a recurrent model's temporal term (absent: 0, none; see
    /// [`augment::batch_temporal`]).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub temporal_weight: f64,
    /// Weights the run started from (`train --init`: a training folder or a `.safetensors`
    /// file in one) instead of the seeded initialisation; absent when it did not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<PathBuf>,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// A [`Schedule`] or [`Recipe`] field out of range: `field` as a plan names it, `why` the rest
/// of the sentence. [`Invalid::flag`] words it as `train`'s flag.
#[derive(Debug, Clone, PartialEq)]
pub struct Invalid {
    pub field: &'static str,
    pub why: String,
}

impl Invalid {
    fn new(field: &'static str, why: String) -> Self {
        Invalid { field, why }
    }
    /// `--ssim-weight must be in [0, 10], got 11`.
    pub fn flag(&self) -> String {
        let flag = self.field.replace('_', "-");
        let why = self.why.replace("+ epochs2", "+ --epochs2");
        format!("--{flag} {why}")
    }
}

/// `ssim_weight must be in [0, 10], got 11`.
impl std::fmt::Display for Invalid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} {}", self.field, self.why)
    }
}

/// The schedule of a training run: the one source of its defaults (the published schedule),
/// which `train`'s flags and a study plan's `"schedule"` both take.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct Schedule {
    /// Epochs of phase 1 (α·L1 + (1−α)·HFEN).
    pub epochs1: usize,
    /// Epochs of phase 2 (L2).
    pub epochs2: usize,
    /// Images per batch (at least 2: batch norm).
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Seed of the initialisation and of the batch order.
    pub seed: u64,
    /// At most this many training views, spread evenly over the split (0 = all).
    pub max_train_views: usize,
    pub lr_decay: LrDecay,
}

impl Default for Schedule {
    fn default() -> Self {
        Schedule {
            epochs1: 30,
            epochs2: 20,
            batch: 32,
            lr: 1e-3,
            seed: 0,
            max_train_views: 0,
            lr_decay: LrDecay::Constant,
        }
    }
}

impl Schedule {
    /// A schedule that cannot train.
    pub fn validate(&self) -> std::result::Result<(), Invalid> {
        if self.batch < 2 {
            return Err(Invalid::new(
                "batch",
                format!("must be at least 2 (batch norm), got {}", self.batch),
            ));
        }
        if !self.lr.is_finite() || self.lr <= 0.0 {
            return Err(Invalid::new(
                "lr",
                format!("must be positive, got {}", self.lr),
            ));
        }
        if self.epochs1 + self.epochs2 == 0 {
            return Err(Invalid::new(
                "epochs1",
                "+ epochs2 must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// The loss and augmentation of a training run: the one source of their defaults, which
/// `train`'s flags and a study plan's runs (which embed this struct) both take.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default)]
pub struct Recipe {
    /// Phase-1 loss α·L1 + (1−α)·HFEN.
    pub alpha: f64,
    /// Weight of 1 − SSIM in the phase-1 loss; 0 = off.
    pub ssim_weight: f64,
    pub aug_flips: bool,
    pub aug_permute: bool,
    /// a in 2^U(−a, a); 0 = off.
    pub aug_exposure: f64,
    /// A recurrent model's temporal term: this weight times the L1 distance, where the warp
    /// is valid, to the output whose change from the warped previous output is the
    /// reference's change; 0 = off.
    pub temporal_weight: f64,
}

impl Default for Recipe {
    fn default() -> Self {
        Recipe {
            alpha: 1.0,
            ssim_weight: 0.0,
            aug_flips: false,
            aug_permute: false,
            aug_exposure: 0.0,
            temporal_weight: 0.0,
        }
    }
}

impl Recipe {
    /// A weight out of its range.
    pub fn validate(&self) -> std::result::Result<(), Invalid> {
        if !(0.0..=1.0).contains(&self.alpha) {
            return Err(Invalid::new(
                "alpha",
                format!("must be in [0, 1], got {}", self.alpha),
            ));
        }
        if !(0.0..=10.0).contains(&self.ssim_weight) {
            return Err(Invalid::new(
                "ssim_weight",
                format!("must be in [0, 10], got {}", self.ssim_weight),
            ));
        }
        if !(0.0..=10.0).contains(&self.temporal_weight) {
            return Err(Invalid::new(
                "temporal_weight",
                format!("must be in [0, 10], got {}", self.temporal_weight),
            ));
        }
        if !(0.0..=16.0).contains(&self.aug_exposure) {
            return Err(Invalid::new(
                "aug_exposure",
                format!("must be in [0, 16] stops, got {}", self.aug_exposure),
            ));
        }
        Ok(())
    }
    pub fn augment(&self) -> augment::Augment {
        augment::Augment {
            flips: self.aug_flips,
            permute: self.aug_permute,
            exposure: self.aug_exposure,
        }
    }
}

impl TrainConfig {
    /// The run that `model`, `recipe` and `schedule` describe, on the dataset `data`.
    pub fn new(
        data: PathBuf,
        model: ModelConfig,
        recipe: &Recipe,
        schedule: &Schedule,
        init: Option<PathBuf>,
    ) -> Self {
        TrainConfig {
            data,
            model,
            alpha: recipe.alpha,
            ssim_weight: recipe.ssim_weight,
            epochs_phase1: schedule.epochs1,
            epochs_phase2: schedule.epochs2,
            lr: schedule.lr,
            batch: schedule.batch,
            seed: schedule.seed,
            max_train_views: schedule.max_train_views,
            augment: recipe.augment(),
            lr_decay: schedule.lr_decay,
            temporal_weight: recipe.temporal_weight,
            init,
        }
    }
}

/// How the learning rate moves over a run.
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
pub enum LrDecay {
    /// `--lr` throughout (the published schedule).
    #[default]
    Constant,
    /// `--lr` through phase 1, then a half cosine over phase 2's epochs down to 1 % of it
    /// (over phase 1 when there is no phase 2), so the last epochs take small steps.
    Cosine,
}

impl LrDecay {
    fn is_constant(&self) -> bool {
        *self == LrDecay::Constant
    }
}

/// The floor of [`LrDecay::Cosine`], as a fraction of `--lr`.
pub const COSINE_FLOOR: f64 = 0.01;

impl TrainConfig {
    /// The learning rate of `epoch` (0-based); fixed per epoch, so `--resume` repeats it.
    pub fn lr_at(&self, epoch: usize) -> f64 {
        match self.lr_decay {
            LrDecay::Constant => self.lr,
            LrDecay::Cosine => {
                let (start, len) = if self.epochs_phase2 > 0 {
                    (self.epochs_phase1, self.epochs_phase2)
                } else {
                    (0, self.epochs_phase1)
                };
                if epoch < start || len == 0 {
                    return self.lr;
                }
                let t = ((epoch - start) as f64 / len as f64).min(1.0);
                let c = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
                self.lr * (COSINE_FLOOR + (1.0 - COSINE_FLOOR) * c)
            }
        }
    }
    pub fn epochs(&self) -> usize {
        self.epochs_phase1 + self.epochs_phase2
    }
    pub fn phase(&self, epoch: usize) -> u8 {
        if epoch < self.epochs_phase1 {
            1
        } else {
            2
        }
    }
}

/// One epoch of the training log.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    pub phase: u8,
    pub train_loss: f64,
    pub val_psnr: f64,
    pub seconds: f64,
    pub images_per_s: f64,
}

#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    pub epochs_done: usize,
    pub step: u64,
    pub history: Vec<EpochLog>,
    pub wall_seconds: f64,
}

/// A split loaded into memory.
pub struct Loaded {
    /// N×C×H×W transformed model inputs.
    pub inputs: Tensor,
    /// N×3×H×W transformed targets (what the loss compares).
    pub targets: Tensor,
    /// Linear references and the linear noisy rgb, per view (for PSNR).
    pub refs: Vec<Vec<f32>>,
    pub noisy_rgb: Vec<Vec<f32>>,
    /// Linear inputs (N×C×H×W) and references (N×3×H×W), kept for augmentation.
    pub raw_inputs: Vec<f32>,
    pub raw_targets: Vec<f32>,
    /// Frame height and width.
    pub size: (usize, usize),
    pub len: usize,
    /// A recurrent model's camera paths through the split (see [`refresh_history`]).
    pub paths: Option<crate::temporal::Pairs>,
    /// A recurrent model's temporal term, N×4×H×W linear: `W(o_{t−1}) − W(r_{t−1})` and the
    /// warp's mask (see [`augment::batch_temporal`]); made by [`refresh_history`].
    pub temporal: Vec<f32>,
}

/// Load views of a split and apply the model's input transform.
pub fn load_split(
    ds: &Dataset,
    split: Split,
    config: &ModelConfig,
    max: usize,
    dev: &Device,
) -> Result<Loaded> {
    let f = crate::data::load_frames(ds, Some(split), &config.features, max, config.multiple())?;
    let (w, h, len) = (f.w, f.h, f.len());
    let n = w * h;
    let c = config.in_channels();
    let paths = if config.recurrent && len > 0 {
        Some(sequence_pairs(ds, &f.names, split)?)
    } else {
        None
    };
    let raw_inputs = if config.recurrent {
        let cf = config.features.channels();
        f.inputs
            .chunks(cf * n)
            .flat_map(|fr| model::recurrent::widen(config, fr.to_vec(), n))
            .collect()
    } else {
        f.inputs
    };
    let mut raw_targets = Vec::with_capacity(len * 3 * n);
    let mut targets = Vec::with_capacity(len * 3 * n);
    for (i, t) in f.refs.iter().enumerate() {
        // the target is transformed like the input's rgb (demodulated by the input's albedo)
        let mut tt = t.clone();
        augment::transform_target(config, &mut tt, &raw_inputs[i * c * n..(i + 1) * c * n], n);
        targets.extend(tt);
        raw_targets.extend_from_slice(t);
    }
    let mut inputs = raw_inputs.clone();
    crate::model::transform_input(config, &mut inputs, len, n);
    let (refs, noisy) = (f.refs, f.noisy);
    Ok(Loaded {
        inputs: Tensor::from_vec(inputs, (len, c, h, w), dev)?,
        targets: Tensor::from_vec(targets, (len, 3, h, w), dev)?,
        refs,
        noisy_rgb: noisy,
        raw_inputs,
        raw_targets,
        size: (h, w),
        len,
        paths,
        temporal: vec![],
    })
}

/// The camera paths of the views `names` of a split, for a recurrent model: every view must
/// be a frame of one (a view that is not cannot be given a history).
fn sequence_pairs(ds: &Dataset, names: &[String], split: Split) -> Result<crate::temporal::Pairs> {
    crate::temporal::load_pairs(ds, names, |i| names[i].clone())?.ok_or_else(|| {
        UsageError(format!(
            "{}: a recurrent model trains on camera paths (render_cycles.py --sequence F), and \
             no {} view of it is on one",
            ds.dir.display(),
            split.name()
        ))
        .into()
    })
}

/// A recurrent model's history, made by the model itself: every path of `data` run frame by
/// frame in evaluation mode (the paths side by side, one batch per frame index), each frame
/// given the previous frame's output warped into it and the warp's mask (a path's first frame
/// and a frame after a cut: its own noisy rgb and a zero mask), written into the inputs the
/// next steps train on. Returns each view's linear output: the model's recurrent
/// prediction of the split. The history does not carry gradients (truncated to one step, as
/// the recurrent denoisers' training with a stored previous output).
pub fn refresh_history(model: &UNet, data: &mut Loaded) -> Result<Vec<Vec<f32>>> {
    let cfg = &model.config;
    let Some(paths) = &data.paths else {
        return predict(model, data, 64);
    };
    let (h, w) = data.size;
    let (hw, c) = (h * w, cfg.in_channels());
    let mut warp_into: HashMap<usize, (usize, &crate::temporal::Warp)> = HashMap::new();
    for (p, cur, wp) in &paths.pairs {
        warp_into.insert(*cur, (*p, wp));
    }
    let mut outs: Vec<Vec<f32>> = vec![vec![]; data.len];
    let mut temporal = vec![0f32; data.len * 4 * hw];
    let longest = paths.ordered.iter().map(|o| o.len()).max().unwrap_or(0);
    for f in 0..longest {
        let idx: Vec<usize> = paths
            .ordered
            .iter()
            .filter_map(|o| o.get(f).copied())
            .collect();
        let mut x = Vec::with_capacity(idx.len() * c * hw);
        for &i in &idx {
            let frame = &mut data.raw_inputs[i * c * hw..(i + 1) * c * hw];
            match warp_into.get(&i) {
                Some((p, wp)) => {
                    let hist = wp.apply(&outs[*p]);
                    model::recurrent::fill_frame(cfg, frame, hw, Some((&hist, &wp.valid)));
                    let r = wp.apply(&data.raw_targets[*p * 3 * hw..(*p + 1) * 3 * hw]);
                    let t = &mut temporal[i * 4 * hw..(i + 1) * 4 * hw];
                    for k in 0..3 * hw {
                        t[k] = hist[k] - r[k];
                    }
                    for (m, &v) in t[3 * hw..].iter_mut().zip(&wp.valid) {
                        *m = if v { 1.0 } else { 0.0 };
                    }
                }
                None => model::recurrent::fill_frame(cfg, frame, hw, None),
            }
            x.extend_from_slice(frame);
        }
        model::transform_input(cfg, &mut x, idx.len(), hw);
        let xt = Tensor::from_vec(x, (idx.len(), c, h, w), data.inputs.device())?;
        let y = transform_out(cfg, &model.forward_t(&xt, false)?, &xt)?;
        for (k, &i) in idx.iter().enumerate() {
            outs[i] = y.get(k)?.flatten_all()?.to_vec1::<f32>()?;
        }
    }
    let mut inputs = data.raw_inputs.clone();
    model::transform_input(cfg, &mut inputs, data.len, hw);
    data.inputs = Tensor::from_vec(inputs, (data.len, c, h, w), data.inputs.device())?;
    data.temporal = temporal;
    Ok(outs)
}

/// Run the model (eval mode) over a loaded split in batches; linear outputs per view.
pub fn predict(model: &UNet, data: &Loaded, batch: usize) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::with_capacity(data.len);
    let mut i = 0;
    while i < data.len {
        let b = batch.min(data.len - i);
        let x = data.inputs.narrow(0, i, b)?;
        let y = transform_out(&model.config, &model.forward_t(&x, false)?, &x)?;
        for k in 0..b {
            out.push(y.get(k)?.flatten_all()?.to_vec1::<f32>()?);
        }
        i += b;
    }
    Ok(out)
}

/// One optimisation step: `objective(model(x), target)`, its gradients, one Adam update;
/// returns the loss. On lightspeed's f32 kernels the network's backward is the hand-written
/// one of [`crate::model::tape`] and the loss's gradient [`loss::Objective::value_and_grad`];
/// otherwise candle's autograd runs the whole graph.
pub fn train_step(
    model: &UNet,
    opt: &mut adam::Adam,
    x: &Tensor,
    target: &Tensor,
    objective: loss::Objective,
    temporal: Option<&loss::TemporalTerm>,
) -> candle_core::Result<f64> {
    keep_freed_memory();
    if !model.tape_supported(x) {
        let y = model.forward_t(x, true)?;
        let mut l = objective.loss(&y, target)?;
        if let Some(t) = temporal {
            l = (l + t.loss(&y)?)?;
        }
        opt.backward_step(&l)?;
        return loss::scalar(&l);
    }
    let (y, tape) = model.forward_tape(x)?;
    let (mut value, mut dy) = objective.value_and_grad(&y, target)?;
    if let Some(t) = temporal {
        let (v, g) = t.value_and_grad(&y)?;
        value += v;
        dy = (dy + g)?;
    }
    let grads = model.backward_tape(tape, &dy)?;
    opt.step_with(&grads)?;
    Ok(value)
}

/// Have glibc keep freed memory for reuse (once, process-wide): a step allocates and frees
/// its activations and gradients (8 MB each at width 16, batch 32), and glibc's adaptive
/// thresholds at times hand such blocks back to the kernel, which faults them in again as
/// fresh zeroed pages on the next step: about 8,200 page faults (32 MB) a step at width 16
/// once the kernels stopped zeroing their outputs (`perf stat -e page-faults` over 3 and 13
/// steps of `step_time`), none with this; step 0.117 → 0.103 s (6 interleaved rounds).
/// Allocations under 1 GiB now come from the heap, and up to 1 GiB of free heap stays
/// mapped.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        // SAFETY: mallopt only changes allocator parameters; any time is allowed.
        ONCE.call_once(|| unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        });
    }
}

fn var_tensors(varmap: &candle_nn::VarMap) -> HashMap<String, Tensor> {
    let data = varmap.data().lock().expect("varmap lock");
    data.iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

/// `train --init`: the run starts from a trained model's weights (batch-norm statistics
/// included) instead of the seeded initialisation. `init` is a training folder (its
/// `model.safetensors`) or a `.safetensors` file in one (`model.safetensors`, or
/// `checkpoint.safetensors`, whose optimizer state is not used); the folder's `config.json`
/// must describe the architecture being trained (where its aux were read from may differ:
/// `--aux clean` fine-tunes a model trained on 1-spp aux). Checked before any data is read;
/// returns the weights file.
pub fn resolve_init(init: &Path, config: &ModelConfig) -> Result<PathBuf> {
    let (dir, file) = if init.is_dir() {
        (init.to_path_buf(), init.join(WEIGHTS))
    } else if init.extension().is_some_and(|e| e == "safetensors") {
        let dir = match init.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        (dir, init.to_path_buf())
    } else if init.exists() {
        return Err(UsageError(format!(
            "--init {}: not a training folder or a .safetensors file (an ONNX file holds \
             folded weights that cannot be trained further: pass the training folder it was \
             exported from)",
            init.display()
        ))
        .into());
    } else {
        return Err(
            UsageError(format!("--init {}: no such file or folder", init.display())).into(),
        );
    };
    let theirs = crate::checkpoint::read_config(&dir)
        .map_err(|e| UsageError(format!("--init {}: {}", init.display(), e.0)))?;
    // the aux source is not architecture: a model trained on 1-spp aux may be fine-tuned on
    // clean aux (and back), the same channels in the same order
    let same_arch = {
        let mut t = theirs.clone();
        t.features = t.features.with_aux(config.features.1);
        // a recurrent model may start from the per-frame model it widens
        t.recurrent |= config.recurrent;
        // and a stem model from one without: every layer but the stem and the head is the same;
        // its level-0 width, only the stem's output width there, may be wider (the layer that
        // reads the stem keeps its trained input channels, the new ones start at zero)
        let wider_stem = config.stem
            && !theirs.stem
            && !t.widths.is_empty()
            && config.widths.len() == t.widths.len()
            && config.widths[0] >= t.widths[0];
        if wider_stem {
            t.width = config.width;
            t.widths[0] = config.widths[0];
        }
        t.stem |= config.stem;
        // a pooled kernel head with smaller kernels may start from one with larger ones: its
        // taps are their centre ones
        if narrows_kernel(&theirs, config) {
            t.kernel_size = config.kernel_size;
        }
        &t == config
    };
    if !same_arch {
        return Err(UsageError(format!(
            "--init {}: its architecture is not the one the flags ask for; pass {}",
            init.display(),
            theirs.train_flags()
        ))
        .into());
    }
    if !file.is_file() {
        return Err(UsageError(format!("--init {}: no such file", file.display())).into());
    }
    Ok(file)
}

/// Whether `train --init` may start `config` from `theirs` by keeping the centre taps of its
/// kernels: both per-frame pooled kernel heads (each scale's own softmax, so dropping a
/// scale's outer taps renormalises that scale alone) and `theirs` with the larger kernels.
/// With 3×3 taps instead of 5×5 the default's design keeps its quality at 1.14–1.28× the
/// frames/s (docs/experiments.md, "The albedo-detail front").
pub fn narrows_kernel(theirs: &ModelConfig, config: &ModelConfig) -> bool {
    let pooled = |c: &ModelConfig| {
        c.head == crate::model::Head::Kernel
            && c.kernel_pyramid == crate::model::Pyramid::Pooled
            && !c.recurrent
    };
    pooled(theirs) && pooled(config) && theirs.kernel_size > config.kernel_size
}

/// The head's rows of a pooled kernel head with `k_from`-tap kernels that a `k_to`-tap one
/// keeps: per scale the centre `k_to × k_to` taps (row-major, as `kernel_head::taps`), then
/// the blend logits and the rest (the detail's) unchanged.
pub fn centre_tap_rows(k_from: usize, k_to: usize, scales: usize, rows: usize) -> Vec<u32> {
    let off = (k_from - k_to) / 2;
    let mut keep = vec![];
    for s in 0..scales {
        for y in 0..k_to {
            for x in 0..k_to {
                keep.push((s * k_from * k_from + (y + off) * k_from + x + off) as u32);
            }
        }
    }
    keep.extend((scales * k_from * k_from) as u32..rows as u32);
    keep
}

/// The axis along which `--init`'s head tensor `name` (shape `have`) has more kernel rows than
/// the model's (`want`): 0 for a 1×1 head's weight and bias, 1 for a stem model's transposed
/// head weight (`[ci, co, 2, 2]`); None when it is not such a head tensor.
fn narrowed_head_axis(
    name: &str,
    config: &ModelConfig,
    have: &[usize],
    want: &[usize],
) -> Option<usize> {
    if config.head != crate::model::Head::Kernel {
        None
    } else if name.starts_with("head.") && have[0] > want[0] {
        Some(0)
    } else if name == "head.weight" && config.stem && have.len() == 4 && have[1] > want[1] {
        Some(1)
    } else {
        None
    }
}

/// `--init`'s weights into `varmap`; a tensor smaller than its variable (a per-frame model's
/// first convolution and head, when a recurrent model widens it) fills the variable's first
/// entries along the axis that differs, the rest 0: the widened model starts as the
/// per-frame one, its history weighed by σ(0) · mask, half wherever the warp is valid. A head
/// with larger kernels ([`narrows_kernel`]) gives its centre taps' rows ([`centre_tap_rows`]).
/// A stem model started from one without keeps the seeded stem and head (the rest is the
/// same layers at the same levels); with a stem wider than that model's level 0, the layer
/// after the stem gets the trained weights on its first input channels and zeros on the rest,
/// so the new stem channels start unused and are learnt (the stem itself is seeded, not zero).
fn load_widened(varmap: &mut candle_nn::VarMap, file: &Path, config: &ModelConfig) -> Result<()> {
    let tensors = candle_core::safetensors::load(file, &Device::Cpu)?;
    let data = varmap.data().lock().expect("varmap lock");
    let stem_from_plain = config.stem && !tensors.contains_key("stem.weight");
    // the layer after the stem, whose input channels are the stem's width
    let stem_reader =
        stem_from_plain.then(|| format!("{}.weight", crate::model::arch::layers(config)[1].name));
    for (name, var) in data.iter() {
        if stem_from_plain && (name.starts_with("stem.") || name.starts_with("head.")) {
            continue;
        }
        let t = tensors
            .get(name)
            .ok_or_else(|| anyhow::anyhow!("no tensor '{name}'"))?;
        let want = var.as_tensor().dims().to_vec();
        let head_rows = |k: usize| {
            let extra = config.head_channels() - config.kernel_scales * config.kernel_size.pow(2);
            config.kernel_scales * k * k + extra
        };
        let t = if t.dims() == want.as_slice() {
            t.clone()
        } else if let Some(axis) = narrowed_head_axis(name, config, t.dims(), &want) {
            // a head with larger kernels: the k whose rows the tensor has (on axis 1 for a
            // stem model's transposed head, which keeps its output channels there)
            let rows = t.dims()[axis];
            let k = (config.kernel_size + 2..=15)
                .step_by(2)
                .find(|&k| rows == head_rows(k))
                .ok_or_else(|| {
                    anyhow::anyhow!("'{name}' is {:?}, the model needs {want:?}", t.dims())
                })?;
            let keep = centre_tap_rows(k, config.kernel_size, config.kernel_scales, rows);
            let idx = Tensor::new(keep.as_slice(), t.device())?;
            t.index_select(&idx, axis)?
        } else {
            if !config.recurrent && stem_reader.as_deref() != Some(name.as_str()) {
                anyhow::bail!("'{name}' is {:?}, the model needs {want:?}", t.dims());
            }
            let axis = (0..want.len())
                .find(|&a| t.dims().get(a) != Some(&want[a]))
                .filter(|&a| t.rank() == want.len() && t.dims()[a] < want[a])
                .ok_or_else(|| {
                    anyhow::anyhow!("'{name}' is {:?}, the model needs {want:?}", t.dims())
                })?;
            let mut pad = want.clone();
            pad[axis] -= t.dims()[axis];
            Tensor::cat(&[t, &Tensor::zeros(pad, t.dtype(), t.device())?], axis)?
        };
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

/// Train (or resume) into `out`. `stop` is set by Ctrl-C: the run stops after the current
/// batch, leaving the last epoch's checkpoint in place.
pub fn train(cfg: &TrainConfig, out: &Path, resume: bool, stop: Arc<AtomicBool>) -> Result<Report> {
    let dev = Device::Cpu;
    let init = match (&cfg.init, resume) {
        (Some(init), false) => Some(resolve_init(init, &cfg.model)?),
        _ => None, // a resumed run continues its own checkpoint
    };
    if out.exists() && !out.is_dir() {
        return Err(UsageError(format!("{}: exists and is not a folder", out.display())).into());
    }
    std::fs::create_dir_all(out)
        .map_err(|e| UsageError(format!("{}: cannot create the folder: {e}", out.display())))?;
    if resume {
        let p = out.join(TRAIN_CONFIG);
        let text = std::fs::read_to_string(&p)
            .map_err(|e| UsageError(format!("--resume: {}: {e}", p.display())))?;
        let old: TrainConfig =
            serde_json::from_str(&text).map_err(|e| UsageError(format!("{}: {e}", p.display())))?;
        if old.model != cfg.model
            || old.alpha != cfg.alpha
            || old.ssim_weight != cfg.ssim_weight
            || old.lr != cfg.lr
            || old.lr_decay != cfg.lr_decay
            || old.batch != cfg.batch
            || old.seed != cfg.seed
            || old.augment != cfg.augment
            || old.temporal_weight != cfg.temporal_weight
        {
            return Err(UsageError(format!(
                "--resume: the flags do not match the checkpoint in {} (checkpoint: {}; flags: {})",
                out.display(),
                serde_json::to_string(&old)?,
                serde_json::to_string(cfg)?
            ))
            .into());
        }
    } else if out.join(CHECKPOINT).exists() {
        return Err(UsageError(format!(
            "{} already holds a checkpoint: pass --resume to continue it, or choose another --out",
            out.display()
        ))
        .into());
    }
    let ds = Dataset::open(&cfg.data)?;
    let mut train = load_split(&ds, Split::Train, &cfg.model, cfg.max_train_views, &dev)?;
    let mut val = load_split(&ds, Split::Val, &cfg.model, 0, &dev)?;
    eprintln!(
        "train: {} train / {} val views, features {} ({} ch), depth {}, widths {}",
        train.len,
        val.len,
        cfg.model.features,
        cfg.model.in_channels(),
        cfg.model.depth,
        cfg.model.widths_label()
    );

    let (model, mut varmap) = model::build(&cfg.model, cfg.seed, DType::F32, &dev)?;
    if let Some(file) = &init {
        load_widened(&mut varmap, file, &cfg.model)
            .map_err(|e| UsageError(format!("--init {}: {e}", file.display())))?;
        check_finite(&varmap, file)?;
    }
    let mut opt = adam::Adam::new(adam::trainable_vars(&varmap), cfg.lr)?;
    let mut state = TrainState::default();
    if resume {
        let ck = out.join(CHECKPOINT);
        varmap
            .load(&ck)
            .map_err(|e| UsageError(format!("{}: {e}", ck.display())))?;
        check_finite(&varmap, &ck)?;
        let tensors = candle_core::safetensors::load(&ck, &dev)?;
        let meta = |k: &str| -> Result<u32> {
            let t = tensors.get(k).ok_or_else(|| {
                UsageError(format!(
                    "{}: no '{k}' tensor: not a checkpoint written by lightspeed train",
                    ck.display()
                ))
            })?;
            t.to_vec1::<u32>()
                .ok()
                .and_then(|v| v.first().copied())
                .ok_or_else(|| UsageError(format!("{}: bad '{k}' tensor", ck.display())).into())
        };
        let epoch = meta("meta.epoch")? as usize;
        let step = u64::from(meta("meta.step")?);
        opt.load_state(&tensors, step)?;
        let st: TrainState = {
            let p = out.join(STATE);
            std::fs::read_to_string(&p)
                .map_err(|e| e.to_string())
                .and_then(|t| serde_json::from_str(&t).map_err(|e| e.to_string()))
                .map_err(|e| UsageError(format!("--resume: {}: {e}", p.display())))?
        };
        state = st;
        state.history.truncate(epoch);
        state.epochs_done = epoch;
        state.step = step;
        eprintln!("train: resuming after epoch {epoch} (step {step})");
    }
    save_json(&out.join(CONFIG), &cfg.model)?;
    save_json(&out.join(TRAIN_CONFIG), cfg)?;

    let total_epochs = cfg.epochs();
    let t_run = Instant::now();
    let wall_before = state.wall_seconds;
    let first_epoch = state.epochs_done;
    for epoch in state.epochs_done..total_epochs {
        let phase = cfg.phase(epoch);
        opt.lr = cfg.lr_at(epoch);
        let mut order: Vec<u32> = (0..train.len as u32).collect();
        order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(
            cfg.seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64),
        ));
        let pb = crate::progress_bar(train.len as u64, "");
        let t0 = Instant::now();
        let (mut loss_sum, mut loss_n) = (0.0, 0usize);
        let features = cfg.model.feature_list();
        if cfg.model.recurrent {
            refresh_history(&model, &mut train)?;
        }
        for (bi, chunk) in order.chunks(cfg.batch).enumerate() {
            if chunk.len() < 2 {
                continue; // batch norm needs at least two samples
            }
            if stop.load(Ordering::SeqCst) {
                pb.abandon();
                anyhow::bail!(Interrupted(out.to_path_buf(), state.epochs_done));
            }
            let temporal = (cfg.temporal_weight > 0.0 && !train.temporal.is_empty())
                .then_some(train.temporal.as_slice());
            let mut tterm = None;
            let (x, t) = if cfg.augment.any() || temporal.is_some() {
                let (h, w) = train.size;
                let mut rng = augment::batch_rng(cfg.seed, epoch, bi);
                let (x, t, tt) = augment::batch_temporal(
                    &cfg.augment,
                    &cfg.model,
                    &features,
                    (&train.raw_inputs, &train.raw_targets, temporal),
                    chunk,
                    (h, w),
                    &mut rng,
                );
                if let Some((tt, mask)) = tt {
                    tterm = Some(loss::TemporalTerm {
                        weight: cfg.temporal_weight,
                        target: tt,
                        mask,
                    });
                }
                let c = cfg.model.in_channels();
                (
                    Tensor::from_vec(x, (chunk.len(), c, h, w), &dev)?,
                    Tensor::from_vec(t, (chunk.len(), 3, h, w), &dev)?,
                )
            } else {
                let idx = Tensor::from_vec(chunk.to_vec(), chunk.len(), &dev)?;
                (
                    train.inputs.index_select(&idx, 0)?,
                    train.targets.index_select(&idx, 0)?,
                )
            };
            let objective = if phase == 1 {
                loss::Objective::Phase1 {
                    alpha: cfg.alpha,
                    ssim: cfg.ssim_weight,
                }
            } else {
                loss::Objective::L2
            };
            let lv = train_step(&model, &mut opt, &x, &t, objective, tterm.as_ref())?;
            loss_sum += lv * chunk.len() as f64;
            loss_n += chunk.len();
            pb.inc(chunk.len() as u64);
            pb.set_message(format!(
                "epoch {}/{} phase {phase} loss {:.4}",
                epoch + 1,
                total_epochs,
                loss_sum / loss_n as f64
            ));
        }
        let secs = t0.elapsed().as_secs_f64();
        pb.finish_and_clear();
        let val_psnr = mean_psnr(&refresh_history(&model, &mut val)?, &val.refs);
        let log = EpochLog {
            epoch: epoch + 1,
            phase,
            train_loss: loss_sum / loss_n.max(1) as f64,
            val_psnr,
            seconds: secs,
            images_per_s: loss_n as f64 / secs,
        };
        let remaining = (total_epochs - epoch - 1) as f64 * t_run.elapsed().as_secs_f64()
            / (epoch + 1 - first_epoch) as f64;
        eprintln!(
            "epoch {:>3}/{} phase {} loss {:.5} val PSNR {:.2} dB (sRGB, peak 1) | {:.1} img/s | ETA {:.0} s",
            log.epoch, total_epochs, phase, log.train_loss, log.val_psnr, log.images_per_s, remaining
        );
        state.history.push(log);
        state.epochs_done = epoch + 1;
        state.step = opt.step;
        state.wall_seconds = wall_before + t_run.elapsed().as_secs_f64();
        // checkpoint: one consistent file first, then the shipped weights and the logs
        let mut ck = var_tensors(&varmap);
        ck.extend(opt.state());
        ck.insert(
            "meta.epoch".into(),
            Tensor::new(&[state.epochs_done as u32], &dev)?,
        );
        ck.insert("meta.step".into(), Tensor::new(&[state.step as u32], &dev)?);
        save_tensors(&out.join(CHECKPOINT), &ck)?;
        save_tensors(&out.join(WEIGHTS), &var_tensors(&varmap))?;
        save_json(&out.join(STATE), &state)?;
        write_log_csv(&out.join(LOG), &state.history)?;
        if let Err(e) = plot::plots(out, &state.history, cfg.epochs_phase1) {
            eprintln!("train: warning: plots not written: {e}");
        }
    }

    // Final report: the test split is touched only here.
    let mut views = HashMap::new();
    for (s, c) in ds.split_counts() {
        views.insert(s.name().to_string(), c.views);
    }
    views.insert("train_used".into(), train.len);
    let (tn, tm) = match load_split(&ds, Split::Test, &cfg.model, 0, &dev) {
        Ok(mut test) => {
            // the noisy frame is the render's own 1 spp, also for a model without the rgb
            // feature (the frame loader reads it from the file then)
            let noisy = Some(mean_psnr(&test.noisy_rgb, &test.refs));
            let m = mean_psnr(&refresh_history(&model, &mut test)?, &test.refs);
            (noisy, Some(m))
        }
        Err(e) => {
            eprintln!("train: no test report: {e}");
            (None, None)
        }
    };
    let n_img: f64 = state
        .history
        .iter()
        .map(|h| h.images_per_s * h.seconds)
        .sum();
    let t_img: f64 = state.history.iter().map(|h| h.seconds).sum();
    let report = Report {
        views,
        test_psnr_noisy: tn,
        test_psnr_model: tm,
        best_val_psnr: state
            .history
            .iter()
            .map(|h| h.val_psnr)
            .fold(f64::NEG_INFINITY, f64::max),
        epochs_run: state.epochs_done,
        wall_seconds: state.wall_seconds,
        train_images_per_s: if t_img > 0.0 { n_img / t_img } else { 0.0 },
    };
    save_json(&out.join(REPORT), &report)?;
    Ok(report)
}

/// Ctrl-C: the run stopped; the checkpoint of the last finished epoch is intact (before the
/// first epoch there is none, and the message says so).
#[derive(Debug)]
pub struct Interrupted(pub PathBuf, pub usize);

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.1 == 0 {
            write!(
                f,
                "interrupted before the first epoch ended; no checkpoint in {}: start again \
                 without --resume",
                self.0.display()
            )
        } else {
            write!(
                f,
                "interrupted; {} holds the checkpoint after epoch {}: continue with --resume",
                self.0.display(),
                self.1
            )
        }
    }
}

impl std::error::Error for Interrupted {}

/// Every weight finite: a checkpoint with NaN or Inf weights (a diverged run, a damaged file)
/// is refused where it is loaded, not exported or resumed into garbage.
fn write_log_csv(path: &Path, history: &[EpochLog]) -> Result<()> {
    crate::io::write_atomic(path, |tmp| -> Result<()> {
        let mut w = csv::Writer::from_path(tmp)?;
        for h in history {
            w.serialize(h)?;
        }
        w.flush()?;
        Ok(())
    })
}
