//! `lightspeed export-onnx`.

use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;

use lightspeed::error::UsageError;

use super::check_output_parent;

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Training folder (config.json + model.safetensors, with report.json and
    /// train_config.json for the metadata when present).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output ONNX file.
    #[arg(long)]
    pub out: PathBuf,
    /// Weight and compute precision: fp32, fp16 (float32 input and output, cast inside), or
    /// int8 (QDQ: int8 weights per output channel, uint8 activations with calibrated ranges;
    /// needs --calibrate or --calibration-from).
    #[arg(long, value_enum, default_value_t = lightspeed::onnx::Precision::Fp32)]
    pub precision: lightspeed::onnx::Precision,
    /// int8: a dataset folder whose frames calibrate the activation ranges (the fp32 model is
    /// run on them): its train split when it has a manifest with one, else all its frames.
    #[arg(long, value_name = "DIR")]
    pub calibrate: Option<PathBuf>,
    /// int8, instead of --calibrate: reuse the activation ranges and weight bits recorded in
    /// an int8 file exported from this same model (e.g. by an earlier lightspeed, whose
    /// graph this one no longer reads), without its calibration frames.
    #[arg(long, value_name = "FILE",
          conflicts_with_all = ["calibrate", "calib_frames", "weight_bits"])]
    pub calibration_from: Option<PathBuf>,
    /// int8: how many frames of --calibrate to run, spread evenly over the folder.
    #[arg(long, default_value_t = lightspeed::onnx::quant::DEFAULT_CALIB_FRAMES)]
    pub calib_frames: usize,
    /// int8: bits of the symmetric per-channel weights, 7 or 8. 7 (the default) runs right on
    /// every x86 CPU; 8 is half a step finer, but ONNX Runtime's and OpenVINO's int8
    /// convolutions can saturate with it on CPUs without VNNI or AMX (AVX2 only, e.g. AMD
    /// Zen 3): use 8 only for files that run where `grep -o 'avx512_vnni\|avx_vnni\|amx_int8'
    /// /proc/cpuinfo` finds one.
    #[arg(long, default_value_t = lightspeed::onnx::quant::DEFAULT_WEIGHT_BITS,
          value_parser = clap::value_parser!(u8).range(7..=8))]
    pub weight_bits: u8,
}

pub fn export_onnx(a: &ExportArgs) -> Result<()> {
    let dir = &a.checkpoint;
    lightspeed::checkpoint::check_training_dir(dir)?;
    check_output_parent(&a.out)?;
    // the training folder's own files are never an export's output (an ONNX file written over
    // model.safetensors loses the weights)
    if let (Ok(out), Ok(d)) = (
        a.out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .canonicalize(),
        dir.canonicalize(),
    ) {
        let name = a.out.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if out == d && lightspeed::checkpoint::OWN_FILES.contains(&name) {
            return Err(UsageError(format!(
                "{}: is the training folder's own {name}; give another --out",
                a.out.display()
            ))
            .into());
        }
    }
    let int8 = a.precision == lightspeed::onnx::Precision::Int8;
    let calibrated = a.calibrate.is_some() || a.calibration_from.is_some();
    match (calibrated, int8) {
        (false, true) => {
            return Err(UsageError(
                "--precision int8 needs --calibrate DIR (frames to calibrate the activations) \
                 or --calibration-from FILE (an int8 export of this model)"
                    .into(),
            )
            .into())
        }
        (true, false) => {
            return Err(UsageError(
                "--calibrate and --calibration-from are for --precision int8".into(),
            )
            .into())
        }
        _ => {}
    }
    if a.calib_frames == 0 {
        return Err(UsageError("--calib-frames must be at least 1".into()).into());
    }
    if let Some(f) = &a.calibration_from {
        // the source file is read, never written: an --out naming it is refused
        if let (Ok(x), Ok(y)) = (f.canonicalize(), a.out.canonicalize()) {
            if x == y {
                return Err(UsageError(format!(
                    "{}: is --calibration-from's file; give another --out",
                    a.out.display()
                ))
                .into());
            }
        }
    }
    let m = match (&a.calibrate, &a.calibration_from) {
        (_, Some(file)) => {
            let m = lightspeed::onnx::export_with_calibration_of(dir, file)?;
            eprintln!("export-onnx: the calibration of {} reused", file.display());
            m
        }
        (Some(data), None) => {
            let m = lightspeed::onnx::export_calibrated(dir, data, a.calib_frames, a.weight_bits)?;
            if let Some(c) = &m.meta.calibration {
                eprintln!(
                    "export-onnx: calibrated on {} frames of {}",
                    c.frames, c.source
                );
            }
            m
        }
        (None, None) => lightspeed::onnx::export_training_dir(dir, a.precision)?,
    };
    // the place was checked before the work; a failure now (a full disk) is not bad input
    lightspeed::io::write_atomic(&a.out, |tmp| std::fs::write(tmp, &m.bytes))?;
    println!(
        "wrote {} ({} bytes, {}, opset {}; features {}, depth {}, widths {}, head {})",
        a.out.display(),
        m.bytes.len(),
        a.precision.name(),
        lightspeed::onnx::OPSET,
        m.meta.config.features,
        m.meta.config.depth,
        m.meta.config.widths_label(),
        m.meta.config.head_label()
    );
    Ok(())
}
