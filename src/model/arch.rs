//! The one description of the UNet: a table of layers in evaluation order, with their names
//! (the checkpoint's VarBuilder paths and the ONNX initializer names), channel counts,
//! resolution levels and the two connections a UNet has besides "the previous layer's
//! output": an encoder level's skip (kept, then max-pooled) and the decoder conv that reads it
//! concatenated after its input. The trainable UNet ([`super::UNet`]: its variables, forward
//! pass and batch-norm folding), the folded inference form ([`super::folded`]), the ONNX
//! builder, the training tape ([`super::tape`]), the weight shapes and the FLOP count all walk
//! this table; a new depth or block type is a change here.
//!
//! For depth `d` and level widths `w(i)` ([`ModelConfig::level_width`]: `w·2^i`, or the
//! config's `widths` table):
//! `enc{i}.conv1`, `enc{i}.conv2` for `i` in `0..d` (3×3 + batch norm + ReLU; `conv2`'s output
//! is level `i`'s skip, then 2×2 max-pooled), `mid.conv1`, `mid.conv2` at level `d` and width
//! `w(d)`, then for `i` from `d − 1` down to 0: `dec{i}.up` (2×2 stride-2 transposed conv to
//! width `w(i)`) and `dec{i}.conv` (3×3 + batch norm + ReLU of `[up, skip i]`), and the 1×1
//! `head` ([`super::ModelConfig::head_channels`] outputs).
//!
//! With [`ModelConfig::stem`] the full-resolution level has no convolutions: a 2×2 stride-2
//! `stem` (space-to-depth and a 1×1 convolution, no ReLU: the next 3×3 conv's batch norm
//! follows it) takes the features straight to level 1 at width `w(0)`, where `enc1.conv1`
//! reads it as it would read level 0's pooled output, and the `head` is a 2×2 stride-2
//! transposed convolution from `dec1.conv` to the head's channels at full resolution
//! (depth 1: from `mid.conv2`). `enc0.*`, `dec0.*` and the 1×1 head are gone; every other layer
//! keeps its name and shape, so a model without the stem can start one with it
//! (`train --init`).

use super::{Head, ModelConfig};

/// The kind of one layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerKind {
    /// 3×3 convolution, padding 1, then (batch norm in training and) ReLU. Weight
    /// `[co, ci, 3, 3]`.
    Conv3x3Relu,
    /// 2×2 transposed convolution, stride 2, with bias. Weight `[ci, co, 2, 2]`.
    Up2x2,
    /// 1×1 convolution with bias. Weight `[co, ci, 1, 1]`.
    Head,
    /// 2×2 convolution, stride 2, with bias and no activation: space-to-depth (channel
    /// `c·4 + ky·2 + kx`), then a 1×1 convolution. Weight `[co, ci, 2, 2]`.
    Stem2x2,
    /// The head as a 2×2 transposed convolution, stride 2, with bias: level 1 to the head's
    /// channels at full resolution. Weight `[ci, co, 2, 2]`.
    HeadUp2x2,
}

impl LayerKind {
    /// The last layer: the head's logits (or the direct head's output).
    pub fn is_head(self) -> bool {
        matches!(self, LayerKind::Head | LayerKind::HeadUp2x2)
    }
    /// A 2×2 stride-2 transposed convolution (weights `[ci, co, 2, 2]`).
    pub fn is_up(self) -> bool {
        matches!(self, LayerKind::Up2x2 | LayerKind::HeadUp2x2)
    }
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layer {
    /// `enc0.conv1`, …: checkpoint path and ONNX initializer prefix.
    pub name: String,
    pub kind: LayerKind,
    /// Input channels (for a decoder conv: its input's plus the skip's).
    pub cin: usize,
    pub cout: usize,
    /// Resolution of the output: `H / 2^level × W / 2^level`.
    pub level: usize,
    /// A decoder conv reads `[previous output, skip of this encoder level]` (channels in that
    /// order).
    pub cat_skip: Option<usize>,
    /// An encoder level's last conv: its output is that level's skip, and the next layer reads
    /// it 2×2 max-pooled.
    pub skip_then_pool: Option<usize>,
}

impl Layer {
    fn new(name: String, kind: LayerKind, cin: usize, cout: usize, level: usize) -> Layer {
        Layer {
            name,
            kind,
            cin,
            cout,
            level,
            cat_skip: None,
            skip_then_pool: None,
        }
    }

    /// The batch norm of a 3×3 conv in the checkpoint: `enc0.conv1` → `enc0.bn1`,
    /// `dec0.conv` → `dec0.bn`.
    pub fn bn_name(&self) -> Option<String> {
        if self.kind != LayerKind::Conv3x3Relu {
            return None;
        }
        let (block, conv) = self.name.rsplit_once('.')?;
        Some(format!("{block}.{}", conv.replacen("conv", "bn", 1)))
    }

    /// The weight's shape as stored (candle and ONNX agree).
    pub fn weight_shape(&self) -> [usize; 4] {
        match self.kind {
            LayerKind::Conv3x3Relu => [self.cout, self.cin, 3, 3],
            LayerKind::Up2x2 | LayerKind::HeadUp2x2 => [self.cin, self.cout, 2, 2],
            LayerKind::Head => [self.cout, self.cin, 1, 1],
            LayerKind::Stem2x2 => [self.cout, self.cin, 2, 2],
        }
    }

    /// Multiply-accumulates per pixel of the full-resolution output.
    pub fn macs_per_pixel(&self) -> f64 {
        let area = 1.0 / 4f64.powi(self.level as i32);
        let per_output = match self.kind {
            LayerKind::Conv3x3Relu => 9.0,
            // each output pixel takes one input pixel's channels
            LayerKind::Up2x2 | LayerKind::Head | LayerKind::HeadUp2x2 => 1.0,
            // and a stem's output pixel four
            LayerKind::Stem2x2 => 4.0,
        };
        area * per_output * (self.cin * self.cout) as f64
    }
}

/// The table for `config`, in evaluation order.
pub fn layers(config: &ModelConfig) -> Vec<Layer> {
    use LayerKind::*;
    let w = |i: usize| config.level_width(i);
    let d = config.depth;
    let mut v = vec![];
    let mut prev = config.in_channels();
    // the stem replaces level 0's encoder convs (and their pooling)
    let first = usize::from(config.stem);
    if config.stem {
        v.push(Layer::new("stem".into(), Stem2x2, prev, w(0), 1));
        prev = w(0);
    }
    for i in first..d {
        v.push(Layer::new(
            format!("enc{i}.conv1"),
            Conv3x3Relu,
            prev,
            w(i),
            i,
        ));
        let mut l = Layer::new(format!("enc{i}.conv2"), Conv3x3Relu, w(i), w(i), i);
        l.skip_then_pool = Some(i);
        v.push(l);
        prev = w(i);
    }
    v.push(Layer::new("mid.conv1".into(), Conv3x3Relu, prev, w(d), d));
    v.push(Layer::new("mid.conv2".into(), Conv3x3Relu, w(d), w(d), d));
    for i in (first..d).rev() {
        v.push(Layer::new(format!("dec{i}.up"), Up2x2, w(i + 1), w(i), i));
        let mut l = Layer::new(format!("dec{i}.conv"), Conv3x3Relu, 2 * w(i), w(i), i);
        l.cat_skip = Some(i);
        v.push(l);
    }
    let (kind, cin) = if config.stem {
        (HeadUp2x2, w(1))
    } else {
        (Head, w(0))
    };
    v.push(Layer::new(
        "head".into(),
        kind,
        cin,
        config.head_channels(),
        0,
    ));
    v
}

/// One step of [`walk`].
pub enum Step<'a, T> {
    /// Run layer `k` of the table on `input` (and, for a decoder conv, the `skip` it
    /// concatenates after it).
    Layer {
        k: usize,
        layer: &'a Layer,
        input: T,
        skip: Option<T>,
    },
    /// 2×2 max-pool the output of `layer`, an encoder level's last conv (its skip is kept).
    Pool { layer: &'a Layer, input: T },
}

/// Walk `layers` in evaluation order from `x`, keeping each encoder level's skip until its
/// decoder conv reads it and pooling after the level: the one place the UNet's wiring is
/// followed. `f` makes each step's output — a tensor for the UNet and its folded form, a
/// graph value's name for the ONNX builder.
pub fn walk<T: Clone, E>(
    layers: &[Layer],
    x: T,
    mut f: impl FnMut(Step<'_, T>) -> Result<T, E>,
) -> Result<T, E> {
    let levels = layers
        .iter()
        .filter_map(|l| l.skip_then_pool)
        .max()
        .map_or(0, |i| i + 1);
    let mut skips: Vec<Option<T>> = vec![None; levels];
    let mut h = x;
    for (k, layer) in layers.iter().enumerate() {
        let skip = layer
            .cat_skip
            .map(|i| skips[i].take().expect("a skip is made before it is read"));
        h = f(Step::Layer {
            k,
            layer,
            input: h,
            skip,
        })?;
        if let Some(i) = layer.skip_then_pool {
            skips[i] = Some(h.clone());
            h = f(Step::Pool { layer, input: h })?;
        }
    }
    Ok(h)
}

/// Multiply-accumulates per pixel ×2 = FLOPs per output pixel of a forward pass: the
/// convolutions of [`layers`], plus the kernel head's weighted sums
/// ([`super::kernel_head::macs_per_pixel`]: its softmax, exp, log, tents, pools and
/// upsampling not counted).
pub fn flops_per_pixel(config: &ModelConfig) -> f64 {
    let mut total: f64 = layers(config).iter().map(Layer::macs_per_pixel).sum();
    if config.head == Head::Kernel {
        total += super::kernel_head::macs_per_pixel(config);
    }
    2.0 * total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_names_shapes_and_connects_every_layer() {
        let cfg = ModelConfig {
            depth: 2,
            width: 8,
            ..Default::default()
        };
        let t = layers(&cfg);
        let names: Vec<&str> = t.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "enc0.conv1",
                "enc0.conv2",
                "enc1.conv1",
                "enc1.conv2",
                "mid.conv1",
                "mid.conv2",
                "dec1.up",
                "dec1.conv",
                "dec0.up",
                "dec0.conv",
                "head"
            ]
        );
        assert_eq!(t[0].weight_shape(), [8, 12, 3, 3]);
        assert_eq!(t[4].weight_shape(), [32, 16, 3, 3]);
        assert_eq!(t[6].weight_shape(), [32, 16, 2, 2]);
        assert_eq!(t[7].weight_shape(), [16, 32, 3, 3]);
        assert_eq!(t[10].weight_shape(), [3, 8, 1, 1]);
        assert_eq!(t[1].skip_then_pool, Some(0));
        assert_eq!(t[9].cat_skip, Some(0));
        assert_eq!(t[1].bn_name().as_deref(), Some("enc0.bn2"));
        assert_eq!(t[9].bn_name().as_deref(), Some("dec0.bn"));
        assert_eq!(t[8].bn_name(), None);
        // each layer reads what the one before it makes (a decoder conv: plus its skip)
        for k in 1..t.len() {
            let skip = t[k].cat_skip.map_or(0, |i| t[2 * i + 1].cout);
            assert_eq!(t[k].cin, t[k - 1].cout + skip, "{}", t[k].name);
        }
    }

    #[test]
    fn the_stem_replaces_the_full_resolution_level() {
        let plain = ModelConfig {
            depth: 3,
            widths: vec![8, 16, 32, 64],
            width: 8,
            ..Default::default()
        };
        let cfg = ModelConfig {
            stem: true,
            ..plain.clone()
        };
        let t = layers(&cfg);
        let names: Vec<&str> = t.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "stem",
                "enc1.conv1",
                "enc1.conv2",
                "enc2.conv1",
                "enc2.conv2",
                "mid.conv1",
                "mid.conv2",
                "dec2.up",
                "dec2.conv",
                "dec1.up",
                "dec1.conv",
                "head"
            ]
        );
        assert_eq!(t[0].weight_shape(), [8, 12, 2, 2]);
        assert_eq!((t[0].level, t[1].cin), (1, 8));
        assert_eq!(t[11].kind, LayerKind::HeadUp2x2);
        assert_eq!(t[11].weight_shape(), [16, 3, 2, 2]);
        assert!(t.iter().all(|l| l.level > 0 || l.kind.is_head()));
        // every layer between keeps its name and shape, so the plain model can start this one
        let p = layers(&plain);
        for l in &t[1..11] {
            assert!(p.contains(l), "{}", l.name);
        }
        // the stem and the transposed head cost what a 1×1 conv at full resolution would
        assert_eq!(t[0].macs_per_pixel(), 12.0 * 8.0);
        assert_eq!(t[11].macs_per_pixel(), 16.0 * 3.0);
    }
}
