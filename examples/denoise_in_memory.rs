//! The library API in one page: open the built-in default model, denoise a frame that is
//! already in memory, and score it against its reference — no files written.
//!
//! ```sh
//! cargo run --release --example denoise_in_memory [NOISY.exr [REF.exr]]
//! ```
//!
//! Without arguments it reads `samples/plaza48/view_00263.noisy.exr` and its `.ref.exr`, and
//! prints the PSNR (clamped sRGB, peak 1) of the noisy frame and of the denoised one. A
//! simulator would fill `features` from its own buffers instead of an EXR file: C×H×W floats,
//! the channels in the order of `model.config().features` (linear radiance, as rendered).

use std::path::PathBuf;

use anyhow::Result;
use lightspeed::data::{features, read_passes};
use lightspeed::metrics::psnr_srgb;
use lightspeed::runtime::{self, RunOptions, RuntimeKind};

fn main() -> Result<()> {
    let args: Vec<PathBuf> = std::env::args().skip(1).map(PathBuf::from).collect();
    let noisy = args
        .first()
        .cloned()
        .unwrap_or_else(|| "samples/plaza48/view_00263.noisy.exr".into());
    let reference = args.get(1).cloned().unwrap_or_else(|| {
        PathBuf::from(noisy.to_string_lossy().replace(".noisy.exr", ".ref.exr"))
    });

    // the default model's built-in copy; a path to any export-onnx file or training folder
    // works the same way
    let opts = RunOptions {
        runtime: RuntimeKind::Tract,
        precision: None,
        threads: 0,
    };
    let model_path = runtime::builtin_path(runtime::DEFAULT_MODEL).expect("built in");
    let model = runtime::open_path(&model_path, &opts)?;

    // the input: the model's features in its order, C×H×W (the model's config says which)
    let img = read_passes(&noisy)?;
    let (h, w) = (img.height, img.width);
    let (x, _) = features::assemble(&img, &model.config().features, None)?;
    let m = model.config().multiple();
    anyhow::ensure!(
        h % m == 0 && w % m == 0,
        "{h}x{w} is not a multiple of {m} (lightspeed denoise pads; this example does not)"
    );

    // one frame in, 3×H×W linear RGB out; a batch is N frames back to back
    let t = std::time::Instant::now();
    let y = model.run(&x, 1, h, w)?;
    let ms = t.elapsed().as_secs_f64() * 1000.0;

    let (r, _) = features::reference_rgb(&read_passes(&reference)?)?;
    let (noisy_rgb, _) = features::reference_rgb(&img)?;
    println!(
        "{}: {w}x{h}, {} input channels; PSNR noisy {:.2} dB -> denoised {:.2} dB \
         (clamped sRGB, peak 1); {ms:.1} ms on tract (first call, plans included)",
        noisy.display(),
        model.config().in_channels(),
        psnr_srgb(&noisy_rgb, &r),
        psnr_srgb(&y, &r),
    );
    Ok(())
}
