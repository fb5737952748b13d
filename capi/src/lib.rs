//! The C ABI of lightspeed (`include/lightspeed.h`): a denoiser created once from a model,
//! batches of frames denoised from caller-owned buffers laid out with byte strides (as OIDN's
//! `oidnSetSharedFilterImage` takes them), the calling thread's last error as a string. Each
//! call gathers the strided passes into the interleaved buffers of
//! [`lightspeed::denoise::denoise_buffers`] (one copy; the EXR path's feature assembly and NaN
//! policy), and scatters the result into the output only once the whole batch has run. Every
//! entry point catches panics: none crosses the boundary.

use std::cell::RefCell;
use std::ffi::{c_char, c_uint, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use lightspeed::denoise::{denoise_buffers, FrameBuffers};
use lightspeed::runtime::{self, ComputePrecision, RunOptions, RuntimeKind};

/// `LsStatus` of the header.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LsStatus {
    Ok = 0,
    InvalidArgument = 1,
    Unsupported = 2,
    Internal = 3,
}

/// `LsImage` of the header: one pass of a batch, strides in bytes (0 = packed).
#[repr(C)]
pub struct LsImage {
    pub data: *mut f32,
    pub channels: usize,
    pub pixel_byte_stride: usize,
    pub row_byte_stride: usize,
    pub image_byte_stride: usize,
}

/// `LsDenoiser` of the header (opaque to C).
pub struct LsDenoiser {
    inner: Box<dyn runtime::Denoiser>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(msg: &str) {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// A failed call: its status and message.
struct Fail(LsStatus, String);

fn invalid(msg: impl Into<String>) -> Fail {
    Fail(LsStatus::InvalidArgument, msg.into())
}

impl From<anyhow::Error> for Fail {
    fn from(e: anyhow::Error) -> Self {
        let status = if lightspeed::is_user_error(&e) {
            LsStatus::InvalidArgument
        } else {
            LsStatus::Internal
        };
        Fail(status, format!("{e:#}"))
    }
}

/// Run `f`, recording its error (or a caught panic) as the thread's last error.
fn guard<T>(fallback: T, f: impl FnOnce() -> Result<T, Fail>) -> (T, LsStatus) {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(v)) => {
            set_error("");
            (v, LsStatus::Ok)
        }
        Ok(Err(Fail(s, msg))) => {
            set_error(&msg);
            (fallback, s)
        }
        Err(p) => {
            let what = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_error(&format!("internal error (a bug): {what}"));
            (fallback, LsStatus::Internal)
        }
    }
}

/// A NUL-terminated argument, or None for NULL.
///
/// # Safety
/// `p` is NULL or points to a NUL-terminated string.
unsafe fn arg(name: &str, p: *const c_char) -> Result<Option<String>, Fail> {
    if p.is_null() {
        return Ok(None);
    }
    CStr::from_ptr(p)
        .to_str()
        .map(|s| Some(s.to_string()))
        .map_err(|_| invalid(format!("{name}: not UTF-8")))
}

/// # Safety
/// `model`, `runtime` and `precision` are NULL or NUL-terminated strings.
#[no_mangle]
pub unsafe extern "C" fn ls_denoiser_new(
    model: *const c_char,
    runtime: *const c_char,
    precision: *const c_char,
    threads: c_uint,
) -> *mut LsDenoiser {
    guard(std::ptr::null_mut(), || {
        use clap::ValueEnum;
        let rt_name = arg("runtime", runtime)?.unwrap_or_else(|| "tract".into());
        let rt = RuntimeKind::from_str(&rt_name, true).map_err(|_| {
            invalid(format!(
                "runtime '{rt_name}': expected tract, ort, candle or openvino"
            ))
        })?;
        let precision = arg("precision", precision)?
            .map(|p| {
                ComputePrecision::from_str(&p, true).map_err(|_| {
                    invalid(format!(
                        "precision '{p}': expected fp32, fp16, bf16 or int8"
                    ))
                })
            })
            .transpose()?;
        if let Some(p) = precision {
            if let Some(why) = runtime::unsupported(rt, p)? {
                return Err(Fail(LsStatus::Unsupported, why));
            }
        }
        let path = match arg("model", model)? {
            Some(p) => PathBuf::from(p),
            None => runtime::builtin_path(runtime::DEFAULT_MODEL)
                .ok_or_else(|| invalid("the built-in default model is missing"))?,
        };
        let opts = RunOptions {
            runtime: rt,
            precision,
            threads: threads as usize,
        };
        let inner = runtime::open_path(&path, &opts)?;
        Ok(Box::into_raw(Box::new(LsDenoiser { inner })))
    })
    .0
}

/// # Safety
/// `denoiser` is NULL or from [`ls_denoiser_new`]; `buf` is NULL or has `len` bytes.
#[no_mangle]
pub unsafe extern "C" fn ls_denoiser_features(
    denoiser: *const LsDenoiser,
    buf: *mut c_char,
    len: usize,
) -> usize {
    guard(0, || {
        let d = denoiser
            .as_ref()
            .ok_or_else(|| invalid("ls_denoiser_features: the denoiser is NULL"))?;
        let s = d.inner.config().features.names().join(",");
        if !buf.is_null() && len > 0 {
            let n = s.len().min(len - 1);
            std::ptr::copy_nonoverlapping(s.as_ptr(), buf as *mut u8, n);
            *buf.add(n) = 0;
        }
        Ok(s.len())
    })
    .0
}

/// The byte offsets of one pass, checked: every stride a multiple of 4 and wide enough for
/// what it steps over (so frames, rows and pixels never overlap), the extent computable.
struct Layout {
    channels: usize,
    pixel: usize,
    row: usize,
    image: usize,
}

fn layout(
    name: &str,
    im: &LsImage,
    channels: &[usize],
    h: usize,
    w: usize,
) -> Result<Layout, Fail> {
    if !channels.contains(&im.channels) {
        return Err(invalid(format!(
            "{name}: {} channels, expected {}",
            im.channels,
            channels
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
                .join(" or ")
        )));
    }
    if !(im.data as usize).is_multiple_of(std::mem::align_of::<f32>()) {
        return Err(invalid(format!("{name}: data is not aligned to 4 bytes")));
    }
    let or = |s: usize, packed: Option<usize>| -> Result<usize, Fail> {
        let packed = packed.ok_or_else(|| invalid(format!("{name}: the frame is too large")))?;
        Ok(if s == 0 { packed } else { s })
    };
    let pixel = or(im.pixel_byte_stride, Some(im.channels * 4))?;
    let row = or(im.row_byte_stride, pixel.checked_mul(w))?;
    let image = or(im.image_byte_stride, row.checked_mul(h))?;
    for (what, s, min) in [
        ("pixel_byte_stride", pixel, Some(im.channels * 4)),
        ("row_byte_stride", row, pixel.checked_mul(w)),
        ("image_byte_stride", image, row.checked_mul(h)),
    ] {
        let min = min.ok_or_else(|| invalid(format!("{name}: the frame is too large")))?;
        if s % 4 != 0 || s < min {
            return Err(invalid(format!(
                "{name}: {what} {s} must be a multiple of 4 and at least {min}"
            )));
        }
    }
    Ok(Layout {
        channels: im.channels,
        pixel,
        row,
        image,
    })
}

/// Offsets in floats of every element, frame-major then row, column, channel.
fn offsets(l: &Layout, n: usize, h: usize, w: usize) -> impl Iterator<Item = usize> + '_ {
    (0..n).flat_map(move |i| {
        (0..h).flat_map(move |y| {
            (0..w).flat_map(move |x| {
                (0..l.channels).map(move |c| (i * l.image + y * l.row + x * l.pixel) / 4 + c)
            })
        })
    })
}

/// # Safety
/// `denoiser` is from [`ls_denoiser_new`]; each non-NULL image's `data` holds `frames` frames
/// of `height × width` pixels at its strides; `output`'s does not overlap the inputs.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn ls_denoise(
    denoiser: *mut LsDenoiser,
    frames: usize,
    height: usize,
    width: usize,
    color: *const LsImage,
    albedo: *const LsImage,
    normal: *const LsImage,
    roughness: *const LsImage,
    depth: *const LsImage,
    output: *const LsImage,
) -> LsStatus {
    guard((), || {
        let d = denoiser
            .as_ref()
            .ok_or_else(|| invalid("ls_denoise: the denoiser is NULL"))?;
        let passes = [color, albedo, normal, roughness, depth];
        let (out, out_l) = output_of(output, height, width)?;
        let y = denoise_images(d, "ls_denoise", frames, height, width, passes, None)?;
        for (o, v) in offsets(&out_l, frames, height, width).zip(y) {
            *out.data.add(o) = v;
        }
        Ok(())
    })
    .1
}

/// The output image and its layout, checked.
///
/// # Safety
/// `output` is NULL or points to an `LsImage`.
unsafe fn output_of(
    output: *const LsImage,
    height: usize,
    width: usize,
) -> Result<(&'static LsImage, Layout), Fail> {
    let out = output
        .as_ref()
        .filter(|o| !o.data.is_null())
        .ok_or_else(|| invalid("output: the image (or its data) is NULL"))?;
    let l = layout("output", out, &[3], height, width)?;
    Ok((out, l))
}

/// Gather the strided passes (color, albedo, normal, roughness, depth) into interleaved
/// buffers and denoise them: N×H×W×3.
///
/// # Safety
/// As [`ls_denoise`]'s.
unsafe fn denoise_images(
    d: &LsDenoiser,
    call: &str,
    frames: usize,
    height: usize,
    width: usize,
    [color, albedo, normal, roughness, depth]: [*const LsImage; 5],
    history: Option<(&[f32], &[bool])>,
) -> Result<Vec<f32>, Fail> {
    if frames == 0 || height == 0 || width == 0 {
        return Err(invalid(format!(
            "{call}: an empty batch ({frames} frames of {height}×{width})"
        )));
    }
    let aov = d
        .inner
        .config()
        .features
        .0
        .contains(&lightspeed::data::Feature::RoughnessAov);
    // each pass: gathered into an interleaved N×H×W×C buffer, or None when absent
    let gather =
        |name: &str, im: *const LsImage, ch: &[usize]| gather(name, im, ch, frames, height, width);
    let color_v = gather("color", color, &[3])?
        .ok_or_else(|| invalid("color: the image (or its data) is NULL"))?;
    let albedo_v = gather("albedo", albedo, &[3])?;
    let normal_v = gather("normal", normal, &[3])?;
    let rough_v = gather("roughness", roughness, if aov { &[1] } else { &[3] })?;
    let depth_v = gather("depth", depth, &[1])?;
    let b = FrameBuffers {
        n: frames,
        h: height,
        w: width,
        color: &color_v,
        albedo: albedo_v.as_deref(),
        normal: normal_v.as_deref(),
        roughness: rough_v.as_deref(),
        depth: depth_v.as_deref(),
        history,
    };
    Ok(denoise_buffers(d.inner.as_ref(), &b)?)
}

/// One pass of `frames` frames gathered into an interleaved N×H×W×C buffer, or None when the
/// image (or its data) is NULL.
///
/// # Safety
/// `im` is NULL or an `LsImage` whose data holds `frames` frames at its strides.
unsafe fn gather(
    name: &str,
    im: *const LsImage,
    ch: &[usize],
    frames: usize,
    height: usize,
    width: usize,
) -> Result<Option<Vec<f32>>, Fail> {
    let Some(im) = im.as_ref().filter(|im| !im.data.is_null()) else {
        return Ok(None);
    };
    let l = layout(name, im, ch, height, width)?;
    let base = im.data as *const f32;
    Ok(Some(
        offsets(&l, frames, height, width)
            .map(|o| *base.add(o))
            .collect(),
    ))
}

/// `LsSequence` of the header (opaque to C): the state of one camera path.
pub struct LsSequence {
    state: lightspeed::temporal::SequenceState,
}

/// A new camera path's state.
#[no_mangle]
pub extern "C" fn ls_sequence_new() -> *mut LsSequence {
    Box::into_raw(Box::new(LsSequence {
        state: Default::default(),
    }))
}

/// # Safety
/// `sequence` and `denoiser` are from [`ls_sequence_new`] and [`ls_denoiser_new`]; the
/// images as [`ls_denoise`]'s for one frame, `depth` not NULL; `camera` points to 16 floats.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn ls_sequence_denoise(
    sequence: *mut LsSequence,
    denoiser: *mut LsDenoiser,
    height: usize,
    width: usize,
    color: *const LsImage,
    albedo: *const LsImage,
    normal: *const LsImage,
    roughness: *const LsImage,
    depth: *const LsImage,
    camera: *const f32,
    fov_deg: f32,
    output: *const LsImage,
) -> LsStatus {
    guard((), || {
        let seq = sequence
            .as_mut()
            .ok_or_else(|| invalid("ls_sequence_denoise: the sequence is NULL"))?;
        let d = denoiser
            .as_ref()
            .ok_or_else(|| invalid("ls_sequence_denoise: the denoiser is NULL"))?;
        if camera.is_null() {
            return Err(invalid(
                "camera: NULL (16 floats, camera-to-world, row-major)",
            ));
        }
        if !(fov_deg > 0.0 && fov_deg < 180.0) {
            return Err(invalid(format!(
                "fov_deg: {fov_deg}, expected 0 < fov_deg < 180"
            )));
        }
        let m = std::slice::from_raw_parts(camera, 16);
        let to_world = [0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|c| m[r * 4 + c]));
        let dv = gather("depth", depth, &[1], 1, height, width)?.ok_or_else(|| {
            invalid("depth: the image (or its data) is NULL (a sequence needs it)")
        })?;
        let normal_planar =
            gather("normal", normal, &[3], 1, height, width)?.map(|v| planar(&v, 3));
        let geo = lightspeed::temporal::Geometry {
            camera: lightspeed::temporal::Camera {
                to_world,
                fov_deg,
                w: width,
                h: height,
            },
            depth: dv,
            normal: normal_planar,
        };
        let (out, out_l) = output_of(output, height, width)?;
        let passes = [color, albedo, normal, roughness, depth];
        let call = "ls_sequence_denoise";
        let y = if d.inner.config().recurrent {
            let history = seq.state.history(&geo);
            let y = denoise_images(
                d,
                call,
                1,
                height,
                width,
                passes,
                history.as_ref().map(|(p, v)| (p.as_slice(), v.as_slice())),
            )?;
            seq.state.remember(geo, planar(&y, 3));
            y
        } else {
            let y = denoise_images(d, call, 1, height, width, passes, None)?;
            let alpha = lightspeed::temporal::ACCUMULATE_ALPHA;
            let (f, _) = seq.state.step(geo, planar(&y, 3), alpha);
            let n = height * width;
            (0..n)
                .flat_map(|i| [f[i], f[n + i], f[2 * n + i]])
                .collect()
        };
        for (o, v) in offsets(&out_l, 1, height, width).zip(y) {
            *out.data.add(o) = v;
        }
        Ok(())
    })
    .1
}

/// An H×W×C interleaved buffer as C planes.
fn planar(v: &[f32], c: usize) -> Vec<f32> {
    (0..c)
        .flat_map(|k| v.iter().skip(k).step_by(c).copied())
        .collect()
}

/// # Safety
/// `sequence` is NULL or from [`ls_sequence_new`], not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn ls_sequence_free(sequence: *mut LsSequence) {
    if !sequence.is_null() {
        drop(Box::from_raw(sequence));
    }
}

/// The calling thread's last error ("" if its last call succeeded).
#[no_mangle]
pub extern "C" fn ls_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// # Safety
/// `denoiser` is NULL or from [`ls_denoiser_new`], not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn ls_denoiser_free(denoiser: *mut LsDenoiser) {
    if !denoiser.is_null() {
        let _ = catch_unwind(AssertUnwindSafe(|| drop(Box::from_raw(denoiser))));
    }
}
