//! The inference form of the UNet: every batch norm folded into the convolution before it, so
//! each layer is one weight and one bias. This is what `export-onnx` writes and what the candle
//! runtime runs, whether the weights come from a training folder or from an ONNX file.
//!
//! Layers, by name (the ONNX initializers are `NAME.weight` and `NAME.bias`), as
//! [`arch::layers`] lists them; the 1×1 `head` makes 3 channels, or k² logits that
//! [`kernel_head`] turns into the output.
//!
//! Only 3×3 convolutions carry batch norm in this UNet. The transposed convolutions feed a
//! concatenation, not a batch norm, so there is nothing to fold into them; they keep their own
//! bias.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Result, Tensor};

use super::{arch, kernel_head, max_pool2x2, Head, ModelConfig};

pub use super::arch::LayerKind;

/// Layer names and kinds in evaluation order ([`arch::layers`]).
pub fn layers(config: &ModelConfig) -> Vec<(String, LayerKind)> {
    arch::layers(config)
        .into_iter()
        .map(|l| (l.name, l.kind))
        .collect()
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
        for l in arch::layers(&config) {
            let (name, shape, co) = (&l.name, l.weight_shape(), l.cout);
            let Some((w, b)) = params.get(name) else {
                candle_core::bail!("layer {name} is missing");
            };
            if w.dims() != shape {
                candle_core::bail!("layer {name}: weight {:?}, expected {shape:?}", w.dims());
            }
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
            [a, b] if a.dtype() == DType::F32 => crate::kernels::conv3x3_cat(a, b, w)?,
            [x] if x.dtype() == DType::F32 => crate::kernels::conv3x3(x, w)?,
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
        let cfg = &self.config;
        if cfg.albedo_detail {
            return super::detail::head_then_detail(cfg, &y, x, false, |l| {
                kernel_head::apply(cfg, l, x)
            });
        }
        super::recurrent::head_then_blend(cfg, &y, x, |y| match cfg.head {
            Head::Direct => Ok(y.clone()),
            Head::Kernel => kernel_head::apply(cfg, y, x),
        })
    }

    /// Run the network (without the kernel head's filter) and show `obs` the input of every
    /// convolution (3×3, a stem and the 1×1 head; not the transposed ones), by layer name, and each
    /// 3×3 convolution's output after its ReLU as `NAME.out`: what int8 calibration measures
    /// (`onnx::quant`).
    pub fn observe_conv_inputs(&self, x: &Tensor, obs: &mut Observer) -> Result<()> {
        self.forward_head(x, obs).map(|_| ())
    }

    /// Up to the last 1×1 convolution: N×[`ModelConfig::head_channels`]×H×W, walking
    /// [`arch::layers`].
    fn forward_head(&self, x: &Tensor, obs: &mut Observer) -> Result<Tensor> {
        let fast = x.dtype() == DType::F32;
        let table = arch::layers(&self.config);
        arch::walk(&table, x.clone(), |step| {
            let (layer, h, skip) = match step {
                arch::Step::Pool { input, .. } => return max_pool2x2(&input),
                arch::Step::Layer {
                    layer, input, skip, ..
                } => (layer, input, skip),
            };
            let name = layer.name.as_str();
            match (layer.kind, skip) {
                (LayerKind::Conv3x3Relu, Some(skip)) => self.conv3x3_relu(name, &[&h, &skip], obs),
                (LayerKind::Conv3x3Relu, None) => self.conv3x3_relu(name, &[&h], obs),
                (LayerKind::Up2x2 | LayerKind::HeadUp2x2, _) => {
                    let (w, b) = self.layer(name)?;
                    if fast {
                        crate::kernels::conv_transpose2x2(&h, w, Some(b))
                    } else {
                        let co = w.dim(1)?;
                        h.conv_transpose2d(w, 0, 0, 2, 1)?
                            .broadcast_add(&b.reshape((1, co, 1, 1))?)
                    }
                }
                (LayerKind::Stem2x2, _) => {
                    obs(name, &[&h])?;
                    let (w, b) = self.layer(name)?;
                    if fast {
                        crate::kernels::conv2x2_stride2(&h, w, Some(b))
                    } else {
                        h.conv2d(w, 0, 2, 1, 1)?
                            .broadcast_add(&b.reshape((1, w.dim(0)?, 1, 1))?)
                    }
                }
                (LayerKind::Head, _) => {
                    obs(name, &[&h])?;
                    let (w, b) = self.layer(name)?;
                    if fast {
                        crate::kernels::conv1x1(&h, w, Some(b))
                    } else {
                        h.conv2d(w, 0, 1, 1, 1)?
                            .broadcast_add(&b.reshape((1, w.dim(0)?, 1, 1))?)
                    }
                }
            }
        })
    }
}
