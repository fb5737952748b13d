//! `lightspeed denoise`.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use lightspeed::error::UsageError;

use super::{check_out_folder, ModelArgs};

#[derive(Args, Debug)]
pub struct DenoiseArgs {
    /// EXR files, or folders of them (`*.ref.exr` references in a folder are skipped).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output folder (created if missing). OUT/NAME.exr and .png of an earlier run are
    /// replaced, as ffmpeg -y or oidnDenoise would; an output that would be one of the inputs,
    /// or that two inputs would share, is refused before anything is written.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Output formats, comma-separated: exr, png.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "exr,png")]
    pub format: Vec<Format>,
    /// References to print PSNR against: a 512-spp EXR (one input) or a folder holding
    /// NAME.ref.exr (or NAME.exr) for input NAME.noisy.exr. Without it, NAME.ref.exr beside an
    /// input is used when present.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Frames per call into the runtime (each runtime also splits a call into its own chunks).
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Aux passes to feed the model: `noisy` (the file's own passes, as the 1-spp render or
    /// your engine wrote them) or `clean` (the file's `CleanAux` view layer, from
    /// `render_cycles.py --clean-aux N`). Default: what the model was trained on. Without
    /// `--model`, `clean` runs the shipped model trained on clean aux
    /// (models/mixed-k9s2-w32-demod-clean.onnx) instead of the default.
    #[arg(long, value_enum)]
    pub aux: Option<lightspeed::data::AuxSource>,
    /// The inputs are frames of camera paths (`render_cycles.py --sequence`; its manifest.csv
    /// beside them gives each frame's path, index, camera and field of view), run in order.
    /// Without --model, --quality or --aux clean it runs the shipped recurrent model,
    /// models/rs-d3w16-k5s4-pooled-rec.onnx (models/README.md).
    /// A recurrent model (`train --recurrent`) is given each frame's history, the previous
    /// output reprojected into it and where that is valid; a per-frame model's output is
    /// blended with the previous output reprojected into it (temporal accumulation, 20 % new
    /// frame, the history clamped to the frame's 3×3 neighbourhood). Either steadies flicker;
    /// a cut (a camera jump) starts afresh. A gap in a path's frames is refused.
    #[arg(long)]
    pub sequence: bool,
    /// With --sequence and a per-frame model: the weight of the new frame in the blend, in
    /// (0, 1] (1: no history). A recurrent model weighs its history itself.
    #[arg(long, default_value_t = lightspeed::temporal::ACCUMULATE_ALPHA)]
    pub sequence_alpha: f32,
}

/// An output format of `denoise`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// OUT/NAME.exr: linear R, G, B, float32.
    Exr,
    /// OUT/NAME.png: sRGB, 8-bit.
    Png,
}

pub fn denoise(a: &DenoiseArgs) -> Result<()> {
    let exr = a.format.contains(&Format::Exr);
    let png = a.format.contains(&Format::Png);
    if !(a.sequence_alpha > 0.0 && a.sequence_alpha <= 1.0) {
        return Err(UsageError(format!(
            "--sequence-alpha {}: must be in (0, 1]",
            a.sequence_alpha
        ))
        .into());
    }
    if a.batch == 0 {
        return Err(UsageError("--batch must be at least 1".into()).into());
    }
    let files = lightspeed::denoise::expand_inputs(&a.inputs)?;
    check_out_folder(&a.out)?;
    if let Some(r) = &a.reference {
        if !r.exists() {
            return Err(
                UsageError(format!("{}: no such reference file or folder", r.display())).into(),
            );
        }
        if r.is_file() && files.len() != 1 {
            return Err(UsageError(format!(
                "{}: a reference file needs exactly one input ({} given); pass a folder",
                r.display(),
                files.len()
            ))
            .into());
        }
    }
    let model = if a.sequence {
        a.model.open_path(&a.model.sequence_path_for(a.aux)?)?
    } else {
        a.model.open_for(a.aux)?
    };
    let t0 = std::time::Instant::now();
    let s = lightspeed::denoise::denoise(
        model.as_ref(),
        &files,
        &lightspeed::denoise::Outputs {
            dir: a.out.clone(),
            exr,
            png,
            reference: a.reference.clone(),
            batch: a.batch,
            aux: a.aux,
            sequence: a.sequence,
            alpha: a.sequence_alpha,
        },
    )?;
    let secs = t0.elapsed().as_secs_f64();
    let mut line = format!(
        "denoised {} frames into {} in {secs:.2} s",
        s.frames,
        a.out.display()
    );
    if let (Some(n), Some(d)) = (s.psnr_noisy, s.psnr_denoised) {
        line += &format!(
            "; PSNR on the {} frames with a reference: noisy {n:.3} dB -> denoised {d:.3} dB (clamped sRGB, peak 1)",
            s.with_reference
        );
    }
    println!("{line}");
    Ok(())
}
