//! The native module of the `lightspeed` Python package: a thin layer over the `lightspeed`
//! crate. Frames arrive as numpy float32 arrays H×W×C (or a batch N×H×W×C), are assembled into
//! the model's features by the same code that reads EXR files (`PassImage` + `assemble`), run
//! with the GIL released, and come back as a new array (or into `out=`).

use std::borrow::Cow;
use std::path::PathBuf;

use numpy::ndarray::{ArrayD, IxDyn};
use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use lightspeed::data::{Feature, FeatureList};
use lightspeed::runtime::{self, ComputePrecision, RunOptions, RuntimeKind};

/// A user error (bad input) as ValueError with the CLI's message, anything else as
/// RuntimeError.
fn py_err(e: anyhow::Error) -> PyErr {
    if lightspeed::is_user_error(&e) {
        PyValueError::new_err(format!("{e:#}"))
    } else {
        PyRuntimeError::new_err(format!("{e:#}"))
    }
}

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// A denoising model opened on one runtime. Thread-safe: one Denoiser may be called from
/// several Python threads; the GIL is released while the network runs, and each runtime
/// serialises inside its engine where it must (ONNX Runtime's session and OpenVINO's requests
/// behind a lock; tract and candle run concurrent calls side by side).
#[pyclass(frozen, module = "lightspeed")]
struct Denoiser {
    inner: Box<dyn runtime::Denoiser>,
    features: FeatureList,
    model: String,
    runtime: RuntimeKind,
}

/// `obj` as a float32 numpy array, or a TypeError naming the argument and what it is.
fn f32_array<'py>(name: &str, obj: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    if let Ok(a) = obj.downcast::<PyArrayDyn<f32>>() {
        return Ok(a.clone());
    }
    let what = match obj.getattr("dtype") {
        Ok(d) => format!(
            "a {} array",
            d.str().map(|s| s.to_string()).unwrap_or_default()
        ),
        Err(_) => obj
            .get_type()
            .name()
            .map(|n| n.to_string())
            .unwrap_or_default(),
    };
    Err(PyTypeError::new_err(format!(
        "{name}: expected a float32 numpy array, got {what} (convert with .astype(np.float32))"
    )))
}

/// An optional buffer of a call: its name, array, allowed channel counts, and whether the
/// model needs it.
type Buffer<'a, 'py> = (
    &'static str,
    &'a Option<PyReadonlyArrayDyn<'py, f32>>,
    &'static [usize],
    bool,
);

/// The arrays of one call, checked: frames, height, width, and whether a batch axis was given.
struct Shape {
    n: usize,
    h: usize,
    w: usize,
    batched: bool,
}

fn shape_of(name: &str, a: &PyReadonlyArrayDyn<f32>, channels: &[usize]) -> PyResult<Shape> {
    let s = a.shape();
    let (n, h, w, c, batched) = match *s {
        [h, w] if channels.contains(&1) => (1, h, w, 1, false),
        [h, w, c] => (1, h, w, c, false),
        [n, h, w, c] => (n, h, w, c, true),
        _ => {
            return Err(value_err(format!(
                "{name}: expected an H×W×C or N×H×W×C float32 array, got shape {s:?}"
            )))
        }
    };
    if !channels.contains(&c) {
        return Err(value_err(format!(
            "{name}: {c} channels, expected {}",
            channels
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
                .join(" or ")
        )));
    }
    if n == 0 || h == 0 || w == 0 {
        return Err(value_err(format!("{name}: an empty array, shape {s:?}")));
    }
    Ok(Shape { n, h, w, batched })
}

/// The array's values in C order: borrowed when it is C-contiguous, else copied once.
fn values<'a>(a: &'a PyReadonlyArrayDyn<f32>) -> Cow<'a, [f32]> {
    match a.as_slice() {
        Ok(s) => Cow::Borrowed(s),
        Err(_) => Cow::Owned(a.as_array().iter().copied().collect()),
    }
}

#[pymethods]
impl Denoiser {
    /// Denoiser(model=None, runtime="tract", precision=None, threads=0, quality=None, aux=None)
    ///
    /// model: an ONNX file from `lightspeed export-onnx` or a training folder; None: the
    ///     built-in default model. The features it needs come from its metadata.
    /// quality: "fast" or "high" instead of model: a shipped tier, as OIDN has them.
    /// aux: the kind of aux buffers you will pass, when model is None: "noisy" (a path
    ///     tracer's 1-spp albedo / normal; the default) or "clean" (a rasteriser's G-buffer,
    ///     anti-aliased and noise-free): "clean" picks the shipped model trained on clean aux.
    /// runtime: "tract" (pure Rust), "ort" (ONNX Runtime from the onnxruntime wheel),
    ///     "candle" or "openvino" (from the openvino wheel).
    /// precision: "fp32", "fp16", "bf16" (OpenVINO on CPUs with bf16 units) or "int8" (an
    ///     int8 file; with model None or a quality, the tier's shipped calibrated int8 file);
    ///     None: the file's own.
    /// threads: 0 = every core.
    #[new]
    #[pyo3(signature = (model=None, runtime="tract", precision=None, threads=0, quality=None, aux=None))]
    fn new(
        model: Option<PathBuf>,
        runtime: &str,
        precision: Option<&str>,
        threads: usize,
        quality: Option<&str>,
        aux: Option<&str>,
    ) -> PyResult<Self> {
        use clap::ValueEnum;
        let rt = RuntimeKind::from_str(runtime, true).map_err(|_| {
            value_err(format!(
                "runtime '{runtime}': expected tract, ort, candle or openvino"
            ))
        })?;
        let precision = precision
            .map(|p| {
                ComputePrecision::from_str(p, true).map_err(|_| {
                    value_err(format!(
                        "precision '{p}': expected fp32, fp16, bf16 or int8"
                    ))
                })
            })
            .transpose()?;
        let aux_kind = match aux {
            None => lightspeed::data::AuxSource::Noisy,
            Some(a) => a
                .parse::<lightspeed::data::AuxSource>()
                .map_err(|_| value_err(format!("aux '{a}': expected noisy or clean")))?,
        };
        let path = match (model, quality) {
            (Some(_), Some(_)) => {
                return Err(value_err("pass model or quality, not both"));
            }
            (Some(_), None) if aux.is_some() => {
                return Err(value_err(
                    "pass model or aux, not both (aux picks a shipped model; a model file \
                     records the aux it was trained on: Denoiser.aux)",
                ));
            }
            (Some(p), None) => p,
            (None, Some(q)) => {
                let q = runtime::Quality::from_str(q, true)
                    .map_err(|_| value_err(format!("quality '{q}': expected fast or high")))?;
                runtime::tier_path_for(q, aux_kind).map_err(py_err)?
            }
            (None, None) => {
                runtime::builtin_path(runtime::shipped_for(aux_kind, false)).expect("built in")
            }
        };
        let opts = RunOptions {
            runtime: rt,
            precision,
            threads,
        };
        let inner = runtime::open_path(&path, &opts).map_err(py_err)?;
        let features = inner.config().features.clone();
        Ok(Denoiser {
            inner,
            features,
            model: path.display().to_string(),
            runtime: rt,
        })
    }

    /// The model's input features, in channel order (e.g. ["rgb", "albedo", "roughness",
    /// "normal"]): which keyword arguments `denoise` needs.
    #[getter]
    fn features(&self) -> Vec<String> {
        self.features
            .0
            .iter()
            .map(|f| f.name().to_string())
            .collect()
    }

    /// The kind of aux buffers the model was trained on: "noisy" (a path tracer's 1-spp
    /// albedo / normal / ...) or "clean" (anti-aliased, noise-free ones, as a rasterising
    /// engine's G-buffer gives them). Either kind can be passed; the model card says what the
    /// other kind costs.
    #[getter]
    fn aux(&self) -> &'static str {
        self.features.1.name()
    }

    fn __repr__(&self) -> String {
        format!(
            "lightspeed.Denoiser(model='{}', runtime='{}', features={})",
            self.model,
            self.runtime.name(),
            self.features
        )
    }

    /// denoise(color, albedo=None, normal=None, roughness=None, depth=None, out=None)
    ///
    /// Every array is float32, H×W×C or a batch N×H×W×C, C-contiguous (any other layout is
    /// copied once), linear as Cycles renders it:
    /// color: H×W×3 radiance (1 spp); albedo: H×W×3 (Diffuse Color + Glossy Color); normal:
    /// H×W×3 world-space; roughness: H×W×3, the glossy radiance (Glossy Direct + Glossy
    /// Indirect) that the `roughness` feature is made of, or H×W×1 a Roughness AOV for
    /// `roughness_aov` models; depth: H×W or H×W×1 distance. Pass those the model's
    /// `features` name. NaN, Inf and negative values are treated as in EXR files.
    /// Returns a new float32 array of color's shape (linear RGB), or writes it into `out`
    /// (float32, color's shape, C-contiguous, writable) and returns `out`; `out` is written
    /// only once the whole batch has run.
    #[pyo3(signature = (color, albedo=None, normal=None, roughness=None, depth=None, out=None))]
    #[allow(clippy::too_many_arguments)]
    fn denoise<'py>(
        &self,
        py: Python<'py>,
        color: &Bound<'py, PyAny>,
        albedo: Option<&Bound<'py, PyAny>>,
        normal: Option<&Bound<'py, PyAny>>,
        roughness: Option<&Bound<'py, PyAny>>,
        depth: Option<&Bound<'py, PyAny>>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        self.denoise_with(py, color, [albedo, normal, roughness, depth], out, None)
    }

    /// Whether the model is recurrent: it takes the previous output, warped into the frame,
    /// as an input (use `Sequence.denoise` along a camera path; `denoise` runs each frame as
    /// a still).
    #[getter]
    fn recurrent(&self) -> bool {
        self.inner.config().recurrent
    }
}

impl Denoiser {
    /// `denoise` with, for a recurrent model, each frame's history (the previous output
    /// warped into it, planar 3×H×W, and its mask).
    fn denoise_with<'py>(
        &self,
        py: Python<'py>,
        color: &Bound<'py, PyAny>,
        [albedo, normal, roughness, depth]: [Option<&Bound<'py, PyAny>>; 4],
        out: Option<&Bound<'py, PyAny>>,
        history: Option<(&[f32], &[bool])>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let color = f32_array("color", color)?.readonly();
        let opt = |name,
                   a: Option<&Bound<'py, PyAny>>|
         -> PyResult<Option<PyReadonlyArrayDyn<'py, f32>>> {
            a.map(|a| f32_array(name, a).map(|a| a.readonly()))
                .transpose()
        };
        let (albedo, normal, roughness, depth) = (
            opt("albedo", albedo)?,
            opt("normal", normal)?,
            opt("roughness", roughness)?,
            opt("depth", depth)?,
        );
        let out = out.map(|o| f32_array("out", o)).transpose()?;
        let s = shape_of("color", &color, &[3])?;
        let need = |f: Feature| self.features.0.contains(&f);
        let aov = need(Feature::RoughnessAov);
        let given: [Buffer; 4] = [
            ("albedo", &albedo, &[3], need(Feature::Albedo)),
            ("normal", &normal, &[3], need(Feature::Normal)),
            (
                "roughness",
                &roughness,
                if aov { &[1] } else { &[3] },
                need(Feature::Roughness) || aov,
            ),
            ("depth", &depth, &[1], need(Feature::Depth)),
        ];
        for (name, a, ch, needed) in &given {
            match a {
                None if *needed => {
                    return Err(value_err(format!(
                        "the model needs the '{name}' buffer (its features: {}); pass {name}=",
                        self.features
                    )))
                }
                Some(a) => {
                    let t = shape_of(name, a, ch)?;
                    if (t.n, t.h, t.w, t.batched) != (s.n, s.h, s.w, s.batched) {
                        return Err(value_err(format!(
                            "{name}: shape {:?} does not match color's {:?}",
                            a.shape(),
                            color.shape()
                        )));
                    }
                }
                None => {}
            }
        }
        let frame = s.h * s.w;
        let bytes = s.n as u128 * frame as u128 * 4 * (self.features.channels() as u128 + 6);
        if bytes > 1 << 40 {
            return Err(value_err(format!(
                "a batch of {}x{}x{} frames needs about {} GB; denoise it in parts",
                s.n,
                s.h,
                s.w,
                bytes >> 30
            )));
        }
        let color_v = values(&color);
        let vals: Vec<Option<Cow<[f32]>>> = given
            .iter()
            .map(|(_, a, _, _)| a.as_ref().map(values))
            .collect();
        let buffers = lightspeed::denoise::FrameBuffers {
            n: s.n,
            h: s.h,
            w: s.w,
            color: &color_v,
            albedo: vals[0].as_deref(),
            normal: vals[1].as_deref(),
            roughness: vals[2].as_deref(),
            depth: vals[3].as_deref(),
            history,
        };
        let inner = &self.inner;
        // feature assembly and the network both run with the GIL released
        let hwc = py
            .detach(|| lightspeed::denoise::denoise_buffers(inner.as_ref(), &buffers))
            .map_err(py_err)?;
        let shape = color.shape().to_vec();
        match out {
            Some(o) => {
                if o.shape() != shape.as_slice() {
                    return Err(value_err(format!(
                        "out: shape {:?}, expected color's {:?}",
                        o.shape(),
                        shape
                    )));
                }
                {
                    let mut w = o
                        .try_readwrite()
                        .map_err(|e| value_err(format!("out: {e}")))?;
                    let dst = w
                        .as_slice_mut()
                        .map_err(|_| value_err("out: not a C-contiguous array"))?;
                    dst.copy_from_slice(&hwc);
                }
                Ok(o)
            }
            None => {
                let a = ArrayD::from_shape_vec(IxDyn(&shape), hwc)
                    .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
                Ok(a.into_pyarray(py))
            }
        }
    }
}

/// Sequence(alpha=0.2)
///
/// The state of one camera path, for frames denoised one by one (what `lightspeed denoise
/// --sequence` does with a folder): `filter` blends each frame's denoised output with the
/// previous filtered frame, reprojected into it from depth and the two cameras (temporal
/// accumulation: 20 % new frame, the history clamped to the frame's 3×3 neighbourhood), which
/// steadies flicker. The first frame, a cut (the camera jumped more than 1 m or 30°) or a
/// change of size starts afresh; `reset()` does so by hand.
#[pyclass(module = "lightspeed")]
struct Sequence {
    state: lightspeed::temporal::SequenceState,
    alpha: f32,
}

#[pymethods]
impl Sequence {
    /// Sequence(alpha=0.2): alpha is the new frame's weight in the blend, in (0, 1].
    #[new]
    #[pyo3(signature = (alpha=lightspeed::temporal::ACCUMULATE_ALPHA))]
    fn new(alpha: f32) -> PyResult<Self> {
        if !(alpha > 0.0 && alpha <= 1.0) {
            return Err(value_err(format!(
                "alpha: {alpha}, expected 0 < alpha <= 1"
            )));
        }
        Ok(Sequence {
            state: Default::default(),
            alpha,
        })
    }

    /// filter(output, depth, camera, fov_deg=70.0, normal=None) -> ndarray
    ///
    /// output: H×W×3 float32, this frame's denoised radiance (Denoiser.denoise's result);
    /// depth: H×W or H×W×1 planar depth (Cycles' Depth pass: distance along the view axis;
    /// 10¹⁰ or inf for the sky); camera: 4×4 camera-to-world matrix (Blender's
    /// `camera.matrix_world`: looks along local −Z, +Y up); fov_deg: horizontal field of view;
    /// normal: H×W×3 world-space normals (optional; sharpens the validity test). Returns a new
    /// H×W×3 float32 array.
    #[pyo3(signature = (output, depth, camera, fov_deg=70.0, normal=None))]
    fn filter<'py>(
        &mut self,
        py: Python<'py>,
        output: &Bound<'py, PyAny>,
        depth: &Bound<'py, PyAny>,
        camera: &Bound<'py, PyAny>,
        fov_deg: f32,
        normal: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let output = f32_array("output", output)?.readonly();
        let s = shape_of("output", &output, &[3])?;
        if s.batched {
            return Err(value_err(
                "output: one frame H×W×3 at a time (a sequence is frame by frame)",
            ));
        }
        let geo = frame_geometry(depth, camera, fov_deg, normal, (s.h, s.w))?;
        let y = planar(&values(&output), 3);
        let (state, alpha) = (&mut self.state, self.alpha);
        let (f, _) = py.detach(|| state.step(geo, y, alpha));
        let n = s.h * s.w;
        let hwc: Vec<f32> = (0..n)
            .flat_map(|i| [f[i], f[n + i], f[2 * n + i]])
            .collect();
        let a = ArrayD::from_shape_vec(IxDyn(output.shape()), hwc)
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        Ok(a.into_pyarray(py))
    }

    /// denoise(denoiser, color, depth, camera, fov_deg=70.0, albedo=None, normal=None,
    /// roughness=None) -> ndarray
    ///
    /// Denoise this frame of the path (H×W×C arrays as `Denoiser.denoise` takes them, one
    /// frame) and carry the state: a recurrent model (`denoiser.recurrent`) is given the
    /// previous output warped into this frame and its validity mask, what it was trained
    /// with; a per-frame model's output is filtered as `filter` does. depth, camera, fov_deg
    /// and normal describe the frame as for `filter` (depth is also passed to the model when
    /// it takes it). Returns a new H×W×3 float32 array.
    #[pyo3(signature = (denoiser, color, depth, camera, fov_deg=70.0, albedo=None, normal=None, roughness=None))]
    #[allow(clippy::too_many_arguments)]
    fn denoise<'py>(
        &mut self,
        py: Python<'py>,
        denoiser: PyRef<'py, Denoiser>,
        color: &Bound<'py, PyAny>,
        depth: &Bound<'py, PyAny>,
        camera: &Bound<'py, PyAny>,
        fov_deg: f32,
        albedo: Option<&Bound<'py, PyAny>>,
        normal: Option<&Bound<'py, PyAny>>,
        roughness: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let c = f32_array("color", color)?.readonly();
        let s = shape_of("color", &c, &[3])?;
        if s.batched {
            return Err(value_err(
                "color: one frame H×W×3 at a time (a sequence is frame by frame)",
            ));
        }
        if !denoiser.inner.config().recurrent {
            let out = denoiser.denoise_with(
                py,
                color,
                [albedo, normal, roughness, Some(depth)],
                None,
                None,
            )?;
            return self.filter(py, out.as_any(), depth, camera, fov_deg, normal);
        }
        let geo = frame_geometry(depth, camera, fov_deg, normal, (s.h, s.w))?;
        let history = self.state.history(&geo);
        let out = denoiser.denoise_with(
            py,
            color,
            [albedo, normal, roughness, Some(depth)],
            None,
            history.as_ref().map(|(p, v)| (p.as_slice(), v.as_slice())),
        )?;
        let y = planar(&values(&out.readonly()), 3);
        self.state.remember(geo, y);
        Ok(out)
    }

    /// reset(): forget the history; the next frame starts afresh.
    fn reset(&mut self) {
        self.state.reset();
    }
}

/// read_exr(path) -> dict
///
/// The passes of a Blender multilayer EXR file (Blender 4 or 5 names; lightspeed's own reader),
/// each as a float32 array H×W×C with channels in R, G, B (or X, Y, Z) order, e.g.
/// {"Combined": H×W×4, "Diffuse Color": H×W×3, "Depth": H×W×1, ...}. A file rendered with
/// clean aux (`render_cycles.py --clean-aux N`) also has its clean passes, prefixed with their
/// view layer: {"CleanAux.Denoising Albedo": H×W×3, ...}.
#[pyfunction]
fn read_exr<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let img = lightspeed::data::read_passes(&path).map_err(|e| value_err(e.to_string()))?;
    let d = PyDict::new(py);
    let clean = img
        .clean_aux
        .as_deref()
        .map(|c| (format!("{}.", c.view_layer), c));
    for (prefix, layer) in std::iter::once((String::new(), &img)).chain(clean) {
        for (name, pass) in &layer.passes {
            d.set_item(format!("{prefix}{name}"), pass_array(py, layer, pass)?)?;
        }
    }
    Ok(d)
}

/// One pass as an `H×W×C` float32 array, its channels in the order R G B, X Y Z, W, A, V.
fn pass_array<'py>(
    py: Python<'py>,
    img: &lightspeed::data::PassImage,
    pass: &lightspeed::data::exr::Pass,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    const ORDER: [&str; 9] = ["R", "G", "B", "X", "Y", "Z", "W", "A", "V"];
    let mut letters: Vec<&String> = pass.channels.keys().collect();
    letters.sort_by_key(|l| ORDER.iter().position(|o| o == l).unwrap_or(ORDER.len()));
    let n = img.width * img.height;
    let c = letters.len();
    let mut v = vec![0f32; n * c];
    for (k, l) in letters.iter().enumerate() {
        for (p, x) in pass.channels[*l].iter().enumerate() {
            v[p * c + k] = *x;
        }
    }
    let a = ArrayD::from_shape_vec(IxDyn(&[img.height, img.width, c]), v)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(a.into_pyarray(py))
}

/// An H×W×C interleaved buffer as C planes.
fn planar(v: &[f32], c: usize) -> Vec<f32> {
    (0..c)
        .flat_map(|k| v.iter().skip(k).step_by(c).copied())
        .collect()
}

/// The geometry of one frame of a path from its depth, camera matrix, field of view and
/// (optional) normals, each checked against the frame's size `(h, w)`.
fn frame_geometry(
    depth: &Bound<'_, PyAny>,
    camera: &Bound<'_, PyAny>,
    fov_deg: f32,
    normal: Option<&Bound<'_, PyAny>>,
    (h, w): (usize, usize),
) -> PyResult<lightspeed::temporal::Geometry> {
    let depth = f32_array("depth", depth)?.readonly();
    let d = shape_of("depth", &depth, &[1])?;
    if (d.h, d.w, d.batched) != (h, w, false) {
        return Err(value_err(format!(
            "depth: shape {:?} does not match output's {:?}",
            depth.shape(),
            [h, w, 3]
        )));
    }
    let cam = f32_array("camera", camera)?.readonly();
    if cam.shape() != [4, 4] {
        return Err(value_err(format!(
            "camera: shape {:?}, expected (4, 4)",
            cam.shape()
        )));
    }
    if !(fov_deg > 0.0 && fov_deg < 180.0) {
        return Err(value_err(format!(
            "fov_deg: {fov_deg}, expected 0 < fov_deg < 180"
        )));
    }
    let m = values(&cam);
    let to_world = [0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|c| m[r * 4 + c]));
    let normal = match normal {
        Some(n) => {
            let n = f32_array("normal", n)?.readonly();
            let t = shape_of("normal", &n, &[3])?;
            if (t.h, t.w, t.batched) != (h, w, false) {
                return Err(value_err(format!(
                    "normal: shape {:?} does not match output's {:?}",
                    n.shape(),
                    [h, w, 3]
                )));
            }
            Some(planar(&values(&n), 3))
        }
        None => None,
    };
    let geo = lightspeed::temporal::Geometry {
        camera: lightspeed::temporal::Camera {
            to_world,
            fov_deg,
            w,
            h,
        },
        depth: values(&depth).into_owned(),
        normal,
    };
    Ok(geo)
}

#[pymodule]
fn _lightspeed(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Denoiser>()?;
    m.add_class::<Sequence>()?;
    m.add_function(wrap_pyfunction!(read_exr, m)?)?;
    m.add("DEFAULT_MODEL", runtime::DEFAULT_MODEL)?;
    Ok(())
}
