//! The inference form of the UNet: every batch norm folded into the convolution before it, so
//! each layer is one weight and one bias. This is what `export-onnx` writes and what the candle
//! runtime runs, whether the weights come from a training folder or from an ONNX file.
//!
//! Layers, by name (the ONNX initializers are `NAME.weight` and `NAME.bias`):
//! `enc{i}.conv1`, `enc{i}.conv2` (3×3, then ReLU; 2×2 max-pool after `conv2`),
//! `mid.conv1`, `mid.conv2`, then for `i` from deepest to 0: `dec{i}.up` (ConvTranspose 2×2
//! stride 2, concatenated with the output of `enc{i}.conv2`), `dec{i}.conv` (3×3, ReLU), and
//! the 1×1 `head` (3 channels, or k² logits that [`kernel_head`] turns into the output).
//!
//! Only 3×3 convolutions carry batch norm in this UNet. The transposed convolutions feed a
//! concatenation, not a batch norm, so there is nothing to fold into them; they keep their own
//! bias.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result, Tensor};

use super::{fastconv, kernel_head, max_pool2x2, Head, ModelConfig};

/// The kind of one layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerKind {
    /// 3×3 convolution, padding 1, then ReLU. Weight `[co, ci, 3, 3]`.
    Conv3x3Relu,
    /// 2×2 transposed convolution, stride 2. Weight `[ci, co, 2, 2]`.
    Up2x2,
    /// 1×1 convolution. Weight `[co, ci, 1, 1]`.
    Head,
}

/// Layer names and kinds in evaluation order.
pub fn layers(config: &ModelConfig) -> Vec<(String, LayerKind)> {
    let mut v = vec![];
    for i in 0..config.depth {
        v.push((format!("enc{i}.conv1"), LayerKind::Conv3x3Relu));
        v.push((format!("enc{i}.conv2"), LayerKind::Conv3x3Relu));
    }
    v.push(("mid.conv1".into(), LayerKind::Conv3x3Relu));
    v.push(("mid.conv2".into(), LayerKind::Conv3x3Relu));
    for i in (0..config.depth).rev() {
        v.push((format!("dec{i}.up"), LayerKind::Up2x2));
        v.push((format!("dec{i}.conv"), LayerKind::Conv3x3Relu));
    }
    v.push(("head".into(), LayerKind::Head));
    v
}

/// Expected weight shape of each layer.
pub fn weight_shapes(config: &ModelConfig) -> BTreeMap<String, [usize; 4]> {
    let w = |i: usize| config.width << i;
    let mut m = BTreeMap::new();
    let mut prev = config.in_channels();
    for i in 0..config.depth {
        m.insert(format!("enc{i}.conv1"), [w(i), prev, 3, 3]);
        m.insert(format!("enc{i}.conv2"), [w(i), w(i), 3, 3]);
        prev = w(i);
    }
    let mw = w(config.depth);
    m.insert("mid.conv1".into(), [mw, prev, 3, 3]);
    m.insert("mid.conv2".into(), [mw, mw, 3, 3]);
    for i in 0..config.depth {
        m.insert(format!("dec{i}.up"), [w(i + 1), w(i), 2, 2]);
        m.insert(format!("dec{i}.conv"), [w(i), 2 * w(i), 3, 3]);
    }
    m.insert("head".into(), [config.head_channels(), w(0), 1, 1]);
    m
}

/// Sees a convolution's inputs (layer name, the tensors concatenated along channels).
pub type Observer<'a> = dyn FnMut(&str, &[&Tensor]) -> Result<()> + 'a;

/// A UNet with batch norm folded in: one (weight, bias) per layer.
#[derive(Debug, Clone)]
pub struct FoldedUNet {
    pub config: ModelConfig,
    pub params: BTreeMap<String, (Tensor, Tensor)>,
}

impl FoldedUNet {
    /// Build from (weight, bias) per layer, checking that every layer is there with the shape
    /// the config implies.
    pub fn new(config: ModelConfig, params: BTreeMap<String, (Tensor, Tensor)>) -> Result<Self> {
        for (name, shape) in weight_shapes(&config) {
            let Some((w, b)) = params.get(&name) else {
                candle_core::bail!("layer {name} is missing");
            };
            if w.dims() != shape {
                candle_core::bail!("layer {name}: weight {:?}, expected {shape:?}", w.dims());
            }
            let co = if name.contains(".up") {
                shape[1]
            } else {
                shape[0]
            };
            if b.dims() != [co] {
                candle_core::bail!("layer {name}: bias {:?}, expected [{co}]", b.dims());
            }
        }
        Ok(FoldedUNet { config, params })
    }

    /// The same model with weights in `dtype` (f32 runs lightspeed's kernels, f16 candle's).
    pub fn to_dtype(&self, dtype: DType) -> Result<Self> {
        let mut params = BTreeMap::new();
        for (k, (w, b)) in &self.params {
            params.insert(k.clone(), (w.to_dtype(dtype)?, b.to_dtype(dtype)?));
        }
        Ok(FoldedUNet {
            config: self.config.clone(),
            params,
        })
    }

    pub fn dtype(&self) -> DType {
        self.params
            .values()
            .next()
            .map(|(w, _)| w.dtype())
            .unwrap_or(DType::F32)
    }

    pub fn device(&self) -> Device {
        self.params
            .values()
            .next()
            .map(|(w, _)| w.device().clone())
            .unwrap_or(Device::Cpu)
    }

    fn layer(&self, name: &str) -> Result<&(Tensor, Tensor)> {
        self.params
            .get(name)
            .ok_or_else(|| candle_core::Error::Msg(format!("layer {name} is missing")))
    }

    /// conv 3×3 + bias + ReLU of `cat(xs, 1)` (one or two inputs); `obs` sees the inputs.
    fn conv3x3_relu(&self, name: &str, xs: &[&Tensor], obs: &mut Observer) -> Result<Tensor> {
        obs(name, xs)?;
        let (w, b) = self.layer(name)?;
        let co = w.dim(0)?;
        let y = match xs {
            [a, b] if a.dtype() == DType::F32 => fastconv::conv3x3_cat(a, b, w)?,
            [x] if x.dtype() == DType::F32 => fastconv::conv3x3(x, w)?,
            _ => Tensor::cat(xs, 1)?.conv2d(w, 1, 1, 1, 1)?,
        };
        let y = y.broadcast_add(&b.reshape((1, co, 1, 1))?)?.relu()?;
        obs(&format!("{name}.out"), &[&y])?;
        Ok(y)
    }

    /// Input N×C×H×W (transformed features, in the model's dtype) → N×3×H×W (transformed
    /// radiance). f32 runs the trainer's matmul kernels; other dtypes candle's own ops.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.forward_head(x, &mut |_, _| Ok(()))?;
        match self.config.head {
            Head::Direct => Ok(y),
            Head::Kernel => kernel_head::apply(&self.config, &y, x),
        }
    }

    /// Run the network (without the kernel head's filter) and show `obs` the input of every
    /// convolution (3×3 and the 1×1 head; not the transposed ones), by layer name, and each
    /// 3×3 convolution's output after its ReLU as `NAME.out`: what int8 calibration measures
    /// (`onnx::quant`).
    pub fn observe_conv_inputs(&self, x: &Tensor, obs: &mut Observer) -> Result<()> {
        self.forward_head(x, obs).map(|_| ())
    }

    /// Up to the last 1×1 convolution: N×[`ModelConfig::head_channels`]×H×W.
    fn forward_head(&self, x: &Tensor, obs: &mut Observer) -> Result<Tensor> {
        let fast = x.dtype() == DType::F32;
        let mut skips = vec![];
        let mut h = x.clone();
        for i in 0..self.config.depth {
            h = self.conv3x3_relu(&format!("enc{i}.conv1"), &[&h], obs)?;
            h = self.conv3x3_relu(&format!("enc{i}.conv2"), &[&h], obs)?;
            skips.push(h.clone());
            h = max_pool2x2(&h)?;
        }
        h = self.conv3x3_relu("mid.conv1", &[&h], obs)?;
        h = self.conv3x3_relu("mid.conv2", &[&h], obs)?;
        for i in (0..self.config.depth).rev() {
            let (w, b) = self.layer(&format!("dec{i}.up"))?;
            let up = if fast {
                fastconv::conv_transpose2x2(&h, w, Some(b))?
            } else {
                let co = w.dim(1)?;
                h.conv_transpose2d(w, 0, 0, 2, 1)?
                    .broadcast_add(&b.reshape((1, co, 1, 1))?)?
            };
            h = self.conv3x3_relu(&format!("dec{i}.conv"), &[&up, &skips[i]], obs)?;
        }
        obs("head", &[&h])?;
        let (w, b) = self.layer("head")?;
        if fast {
            fastconv::conv1x1(&h, w, Some(b))
        } else {
            h.conv2d(w, 0, 1, 1, 1)?
                .broadcast_add(&b.reshape((1, w.dim(0)?, 1, 1))?)
        }
    }
}
