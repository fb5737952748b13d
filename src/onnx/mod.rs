//! ONNX export and import of the folded UNet, with tract-onnx's prost-generated protobuf types
//! (`tract_onnx::pb`) and `prost` for the encoding.
//!
//! The graph (opset 17, IR version 8) uses only Conv, Relu, MaxPool, ConvTranspose, Concat and,
//! in fp16 files, Cast; a kernel head (`model::kernel_head`) adds Constant, Slice, Exp, Sub,
//! Pad, ReduceMax, ReduceSum, Div, Mul, Sum, Add and Log after its logits. Input `input` is `[N, C, H, W]` float32 — the model's features *after*
//! its input transform (metadata `lightspeed.transform`; `log1p` applies `ln(1 + max(x, 0))` to
//! the `rgb` channels, `demod` `ln(1 + max(x, 0) / (albedo + 0.01))` with the pixel's `albedo`
//! channel of the same colour) — and output `output` is `[N, 3, H, W]` float32 in the same
//! transformed space (`exp(y) − 1`, clamped at 0, and for `demod` times `albedo + 0.01`, gives
//! linear radiance). N, H and W are symbolic; H and W must be multiples of 2^depth.
//!
//! fp16 files keep float32 at the edge: a Cast to float16 after the input and a Cast back before
//! the output, with float16 weights and every layer computed in float16. Why fp32 at the edge:
//! every caller (EXR decoding, the transform, PSNR) works in f32, so one interface serves both
//! precisions; the two casts touch 12 + 3 values per pixel against ~25 kFLOP per pixel of
//! convolution; and the transformed inputs (log1p of radiance clamped at 256 ≤ 5.6, ≤ 10.2
//! demodulated, albedo,
//! normals, roughness in [−1, 1]) fit float16's range with room to spare.
//!
//! `metadata_props` carry the model's config (`lightspeed.config`, JSON), so that `denoise` needs
//! no other file, plus readable copies of its fields, the precision, a training data summary
//! and the test PSNR.
//!
//! [`export`] builds the graph from the folded weights; [`import`] reads a file back and
//! checks that its graph is the one export would write.

use candle_core::DType;

use crate::model::folded::FoldedUNet;
use crate::model::ModelConfig;

mod export;
mod import;
pub mod quant;

pub use export::{
    build, build_with, export, export_calibrated, export_training_dir, export_with_calibration_of,
    training_metadata, Layout,
};
pub use import::{load, parse, read_metadata};

pub const OPSET: i64 = 17;
pub const IR_VERSION: i64 = 8;
pub(crate) const KEY_CONFIG: &str = "lightspeed.config";
pub(crate) const KEY_PRECISION: &str = "lightspeed.precision";
pub(crate) const KEY_TRAINING: &str = "lightspeed.training_data";
pub(crate) const KEY_PSNR: &str = "lightspeed.test_psnr_db";
pub(crate) const KEY_CALIBRATION: &str = "lightspeed.calibration";

/// Numeric precision of a model's weights and compute.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    Fp32,
    Fp16,
    /// int8 QDQ (`export-onnx --precision int8 --calibrate DIR`; see [`quant`]).
    Int8,
}

impl Precision {
    /// The precision named `s` in a file's metadata (see [`Precision::name`]).
    pub fn from_name(s: &str) -> Option<Self> {
        [Precision::Fp32, Precision::Fp16, Precision::Int8]
            .into_iter()
            .find(|p| p.name() == s.trim())
    }
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Fp16 => "fp16",
            Precision::Int8 => "int8",
        }
    }
    /// The dtype of the folded weights as read back (int8 weights are dequantized to f32).
    pub fn dtype(self) -> DType {
        match self {
            Precision::Fp32 | Precision::Int8 => DType::F32,
            Precision::Fp16 => DType::F16,
        }
    }
}

/// What an exported file says about itself.
#[derive(Debug, Clone, PartialEq)]
pub struct Metadata {
    pub config: ModelConfig,
    pub precision: Precision,
    /// One line: where the model was trained and on how many views.
    pub training_data: String,
    /// Mean PSNR on the test split (dB, clamped sRGB, peak 1), if the training run measured it.
    pub test_psnr_db: Option<f64>,
    /// int8 files: the activation ranges their scales come from.
    pub calibration: Option<quant::Calibration>,
}

/// A model read from an ONNX file (or exported in memory): its bytes, metadata and weights.
pub struct OnnxModel {
    pub bytes: Vec<u8>,
    pub meta: Metadata,
    /// f32 weights as stored (fp16 files: the float16 values, widened).
    pub folded: FoldedUNet,
}
