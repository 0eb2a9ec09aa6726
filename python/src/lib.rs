//! Python bindings of guided-stereo: `guided_stereo.StereoModel` and friends, numpy arrays in
//! and out, errors as Python exceptions carrying the library's message, and the GIL
//! released while the network runs (other Python threads go on).
//!
//! Conventions, the library's: images `H x W x 3` `uint8` RGB; disparity, confidence and
//! hints `H x W` `float32` in pixels of the left view; a hint of 0 or NaN is no hint.

use std::path::PathBuf;
use std::sync::Mutex;

use guided_stereo::eval::{evaluate, sparsification};
use guided_stereo::guidance::patterns::HintRegion;
use guided_stereo::inference::confidence::DEFAULT_MEASURE;
use guided_stereo::inference::{Stream, TemporalPrior};
use guided_stereo::io::calib::Calibration as RustCalibration;
use guided_stereo::io::pointcloud::point_cloud as rust_point_cloud;
use guided_stereo::io::rig::RigFile;
use guided_stereo::rectify::{check_alignment as rust_check_alignment, Rectifier};
use guided_stereo::{
    burn::prelude::Device, BandChoice, Confidence, Disparity, GuidanceConfig, GuidanceMode,
    HintGuidance, PsmNetConfig, RgbImage, SparseHints, StereoModel as RustModel, WeightedMedian,
    WeightsSource,
};
use numpy::ndarray::{Array1, Array2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyOSError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

create_exception!(
    _native,
    GuidedStereoError,
    PyException,
    "Bad input or a failure of guided-stereo; the message names the file or parameter."
);

/// The library's error as a Python exception: `OSError` for files that cannot be read or
/// written, `GuidedStereoError` for the rest, with the library's message either way.
fn py_err(e: guided_stereo::Error) -> PyErr {
    match e {
        guided_stereo::Error::Io { .. } => PyOSError::new_err(e.to_string()),
        other => GuidedStereoError::new_err(other.to_string()),
    }
}

fn invalid(message: String) -> PyErr {
    GuidedStereoError::new_err(message)
}

/// An `H x W x 3` uint8 array (any strides) as the library's image; `what` names it in errors.
fn image_from(a: &PyReadonlyArray3<'_, u8>, what: &str) -> PyResult<RgbImage> {
    let v = a.as_array();
    let (h, w, c) = v.dim();
    if c != 3 {
        return Err(invalid(format!(
            "{what}: expected an H x W x 3 RGB array, found shape ({h}, {w}, {c})"
        )));
    }
    let bytes: Vec<u8> = v.iter().copied().collect();
    RgbImage::from_rgb8(w, h, &bytes).map_err(py_err)
}

/// An `H x W` float32 array (any strides) as row-major values.
fn map_from(a: &PyReadonlyArray2<'_, f32>) -> (usize, usize, Vec<f32>) {
    let v = a.as_array();
    let (h, w) = v.dim();
    (w, h, v.iter().copied().collect())
}

/// An `H x W` float32 numpy array.
type Map<'py> = Bound<'py, PyArray2<f32>>;

/// What one forward gives: the size, the disparity and the confidence when asked for.
struct Output {
    width: usize,
    height: usize,
    disparity: Vec<f32>,
    confidence: Option<Vec<f32>>,
}

impl Output {
    /// `(disparity, confidence)` as `H x W` arrays (the confidence was asked for).
    fn with_confidence(self, py: Python<'_>) -> (Map<'_>, Map<'_>) {
        let confidence = self.confidence.expect("asked for");
        (
            to_2d(py, self.width, self.height, self.disparity),
            to_2d(py, self.width, self.height, confidence),
        )
    }
}

fn to_2d(py: Python<'_>, w: usize, h: usize, data: Vec<f32>) -> Map<'_> {
    Array2::from_shape_vec((h, w), data)
        .expect("h * w values")
        .into_pyarray(py)
}

/// The guidance mode named `name` (none, gsm, expand, f, fs).
fn mode_from(name: &str) -> PyResult<GuidanceMode> {
    name.parse::<GuidanceMode>().map_err(|_| {
        invalid(format!(
            "guidance '{name}': expected none, gsm, expand, f or fs"
        ))
    })
}

/// The guidance settings every call starts from: `settings`, a dict of the `[guidance]`
/// table's keys (a training config's, a checkpoint's record: `reject_radius`, `prior_temp`,
/// ...; the unset ones from the weights), and `guided_area`, the part of the image the hints'
/// sensor covers as the command line's `--guided-area` (`rows:0.4:1`, any `--hint-region`
/// form). A bad key or value is an error that names it; the mode is `guidance`'s.
fn base_config(
    settings: Option<&Bound<'_, PyDict>>,
    guided_area: Option<&str>,
) -> PyResult<GuidanceConfig> {
    let mut cfg = match settings {
        None => GuidanceConfig::new(),
        Some(d) => {
            if d.contains("mode")? {
                return Err(invalid(
                    "settings: 'mode' is not a setting; pass guidance='fs' etc.".into(),
                ));
            }
            let text: String = d
                .py()
                .import("json")?
                .call_method1("dumps", (d,))?
                .extract()?;
            serde_json::from_str(&text).map_err(|e| invalid(format!("settings: {e}")))?
        }
    };
    if let Some(t) = guided_area {
        if cfg.guided_area.is_some() {
            return Err(invalid(
                "guided_area given twice (in settings and as an argument)".into(),
            ));
        }
        let area = t.parse::<HintRegion>();
        cfg.guided_area = Some(area.map_err(|e| invalid(format!("guided_area: {e}")))?);
    }
    Ok(cfg)
}

/// A PSMNet with its weights, ready to predict disparity from a rectified stereo pair (and
/// sparse hints). Load one with `StereoModel.kitti2015()`, `StereoModel.guided()` or
/// `StereoModel.load(path)`.
#[pyclass(module = "guided_stereo")]
struct StereoModel {
    // predict takes &self, but one forward at a time keeps the memory one forward needs.
    model: Mutex<RustModel>,
}

impl StereoModel {
    fn from(source: WeightsSource<'_>) -> PyResult<Self> {
        guided_stereo::device::configure_cpu_threads();
        let model =
            RustModel::load(&PsmNetConfig::new(), source, &Device::flex()).map_err(py_err)?;
        Ok(Self {
            model: Mutex::new(model),
        })
    }

    /// Runs the network (the GIL released) and returns (disparity, confidence) values.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        py: Python<'_>,
        left: PyReadonlyArray3<'_, u8>,
        right: PyReadonlyArray3<'_, u8>,
        hints: Option<PyReadonlyArray2<'_, f32>>,
        guidance: Option<&str>,
        base: &GuidanceConfig,
        confidence: bool,
        disp_range: &str,
        stream: Option<&mut Stream>,
    ) -> PyResult<Output> {
        let (l, r) = (image_from(&left, "left")?, image_from(&right, "right")?);
        let band: BandChoice = disp_range.parse().map_err(py_err)?;
        let hints = hints.map(|h| {
            let (w, h, mut data) = map_from(&h);
            // NaN = no hint, as the library's readers mark it.
            for d in &mut data {
                if d.is_nan() {
                    *d = 0.0;
                }
            }
            SparseHints {
                width: w,
                height: h,
                data,
            }
        });
        let mode = guidance.map(mode_from).transpose()?;
        if hints.is_none() && mode.is_some_and(|m| m != GuidanceMode::None) {
            return Err(invalid(format!(
                "guidance '{}' needs hints",
                guidance.unwrap_or_default()
            )));
        }
        let model = self.model.lock().expect("a forward panicked before");
        let guidance = match (&hints, mode) {
            (None, _) => None,
            (Some(_), None) => Some(model.guidance(model.default_guidance(base.clone()))),
            (Some(_), Some(m)) => Some(model.guidance(base.clone().with_mode(m))),
        }
        .transpose()
        .map_err(py_err)?;
        let (w, h) = (l.width, l.height);
        py.detach(|| {
            let guided = hints
                .as_ref()
                .zip(guidance.as_ref())
                .map(|(h, g)| HintGuidance {
                    hints: h,
                    guidance: g,
                });
            let measure = confidence.then_some(DEFAULT_MEASURE);
            let e = match stream {
                Some(s) => s.next(&model, &l, &r, guided, measure, band)?.estimate,
                None => model.estimate(&l, &r, guided, measure, band)?,
            };
            Ok(Output {
                width: w,
                height: h,
                disparity: e.disparity.data,
                confidence: e.confidence.map(|c| c.data),
            })
        })
        .map_err(py_err)
    }
}

impl StereoModel {
    /// A stream through this model with `prior` and the guidance the weights recommend over
    /// `base`, as `infer --sequence` and `--refine` make it.
    fn stream(&self, prior: TemporalPrior, base: &GuidanceConfig) -> PyResult<Stream> {
        let m = self.model.lock().expect("a forward panicked before");
        let base = m.default_guidance(base.clone());
        Stream::new(&m, Some((prior, &base))).map_err(py_err)
    }

    /// With `refine`, a one-pair stream whose warm start is `infer --refine`'s second pass.
    fn refiner(&self, refine: bool, base: &GuidanceConfig) -> PyResult<Option<Stream>> {
        refine
            .then(|| self.stream(TemporalPrior::default(), base))
            .transpose()
    }
}

#[pymethods]
impl StereoModel {
    /// The official PSMNet KITTI 2015 weights (embedded): no guidance.
    #[staticmethod]
    fn kitti2015() -> PyResult<Self> {
        Self::from(WeightsSource::Kitti2015)
    }

    /// The recommended guided checkpoint (embedded): with hints, it runs the guidance it was
    /// trained with.
    #[staticmethod]
    fn guided() -> PyResult<Self> {
        Self::from(WeightsSource::Guided)
    }

    /// Weights from a file: burn safetensors, a training checkpoint's model.bpk, or an
    /// official PyTorch checkpoint (.tar / .pth, read without executing code from it).
    #[staticmethod]
    fn load(path: PathBuf) -> PyResult<Self> {
        Self::from(WeightsSource::File(&path))
    }

    /// Disparity of the left view, `H x W` float32, from `left` and `right` (`H x W x 3`
    /// uint8 RGB). `hints`: `H x W` float32 disparities, 0 or NaN where there is none.
    /// `guidance`: none, gsm, expand, f or fs (default with hints: what the weights
    /// recorded, else the guided checkpoint's: the hint prior). `disp_range`: the disparity search band, as the command line's
    /// `--disp-range`: "auto" (from the hints, else from sparse patch matches), "full" or
    /// "MIN:MAX" in px. `refine`: two passes, the second with the first's confident
    /// disparities as weak hints, as `infer --refine` (twice the time). `guided_area`: the
    /// part of the image the hints' sensor covers, as `--guided-area` ("rows:0.4:1", any
    /// `--hint-region` form): hints outside it are dropped and outside it the output is the
    /// network's own (None: the guidance reaches as far as it goes). `settings`: a dict of
    /// guidance settings, the keys of a training config's `[guidance]` table and of the
    /// command line's flags (`{"reject_radius": 21, "prior_temp_auto": True}` is
    /// `--reject-radius 21 --prior-temp-auto true`); the rest the weights' own.
    #[pyo3(signature = (left, right, hints=None, guidance=None, disp_range="auto", refine=false, guided_area=None, settings=None))]
    #[allow(clippy::too_many_arguments)] // Python's keyword arguments
    fn predict<'py>(
        &self,
        py: Python<'py>,
        left: PyReadonlyArray3<'py, u8>,
        right: PyReadonlyArray3<'py, u8>,
        hints: Option<PyReadonlyArray2<'py, f32>>,
        guidance: Option<&str>,
        disp_range: &str,
        refine: bool,
        guided_area: Option<&str>,
        settings: Option<&Bound<'py, PyDict>>,
    ) -> PyResult<Map<'py>> {
        let base = base_config(settings, guided_area)?;
        let mut s = self.refiner(refine, &base)?;
        let o = self.run(
            py,
            left,
            right,
            hints,
            guidance,
            &base,
            false,
            disp_range,
            s.as_mut(),
        )?;
        Ok(to_2d(py, o.width, o.height, o.disparity))
    }

    /// `(disparity, confidence)`, both `H x W` float32, as `predict`; the confidence (0..1)
    /// is the network's probability mass within 4 px of its estimate.
    #[pyo3(signature = (left, right, hints=None, guidance=None, disp_range="auto", refine=false, guided_area=None, settings=None))]
    #[allow(clippy::too_many_arguments)] // Python's keyword arguments
    fn predict_with_confidence<'py>(
        &self,
        py: Python<'py>,
        left: PyReadonlyArray3<'py, u8>,
        right: PyReadonlyArray3<'py, u8>,
        hints: Option<PyReadonlyArray2<'py, f32>>,
        guidance: Option<&str>,
        disp_range: &str,
        refine: bool,
        guided_area: Option<&str>,
        settings: Option<&Bound<'py, PyDict>>,
    ) -> PyResult<(Map<'py>, Map<'py>)> {
        let base = base_config(settings, guided_area)?;
        let mut s = self.refiner(refine, &base)?;
        let o = self.run(
            py,
            left,
            right,
            hints,
            guidance,
            &base,
            true,
            disp_range,
            s.as_mut(),
        )?;
        Ok(o.with_confidence(py))
    }

    /// The colour-weighted median filter of every prediction, as the command line's
    /// `--median`: "off" (the default), "on" or "RADIUS:STRIDE:COLOUR".
    #[setter]
    fn set_median(&self, value: &str) -> PyResult<()> {
        let median = WeightedMedian::from_setting(value).map_err(py_err)?;
        self.model.lock().expect("a forward panicked before").median = median;
        Ok(())
    }

    /// The median filter's setting: "off" or "RADIUS:STRIDE:COLOUR".
    #[getter]
    fn median(&self) -> String {
        let m = self.model.lock().expect("a forward panicked before").median;
        m.map_or("off".into(), |m| m.to_string())
    }

    /// Whether clean hints pin the pixels of their expansion region within 6 px of them, as
    /// the command line's `--pin`: True (the default) or False.
    #[setter]
    fn set_pin(&self, value: bool) {
        self.model.lock().expect("a forward panicked before").pin = value;
    }

    /// Whether clean hints pin the pixels near them.
    #[getter]
    fn pin(&self) -> bool {
        self.model.lock().expect("a forward panicked before").pin
    }

    /// The guidance these weights were trained with, as a dict (None for unguided weights).
    fn trained_guidance<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyAny>>> {
        let model = self.model.lock().expect("a forward panicked before");
        model
            .trained_guidance
            .as_ref()
            .map(|g| {
                let json = serde_json::to_string(g).expect("serialisable");
                py.import("json")?.call_method1("loads", (json,))
            })
            .transpose()
    }
}

/// The frames of a video through one model, as `infer --sequence`: each frame's confident
/// disparities are weak hints, and with `disp_range="auto"` the band, of the next.
#[pyclass(module = "guided_stereo")]
struct Sequence {
    model: Py<StereoModel>,
    stream: Mutex<Stream>,
    /// The guidance settings of every frame's hints, the user's and the previous frame's.
    base: GuidanceConfig,
}

#[pymethods]
impl Sequence {
    /// A video through `model`; the prior's settings as `infer --sequence`'s
    /// `--temporal-logit`, `--temporal-stride`, `--temporal-min-confidence` and
    /// `--temporal-track-radius`, `--temporal-smoothing`, `--temporal-gate` and
    /// `--temporal-warm-start`, with their defaults where not given; `guided_area` and
    /// `settings` as `StereoModel.predict`'s.
    #[new]
    #[pyo3(signature = (model, temporal_logit=None, temporal_stride=None, temporal_min_confidence=None, temporal_track_radius=None, temporal_smoothing=None, temporal_gate=None, temporal_warm_start=None, guided_area=None, settings=None))]
    #[allow(clippy::too_many_arguments)] // Python's keyword arguments, one per setting
    fn new(
        py: Python<'_>,
        model: Py<StereoModel>,
        temporal_logit: Option<f64>,
        temporal_stride: Option<usize>,
        temporal_min_confidence: Option<f32>,
        temporal_track_radius: Option<usize>,
        temporal_smoothing: Option<f32>,
        temporal_gate: Option<f32>,
        temporal_warm_start: Option<bool>,
        guided_area: Option<&str>,
        settings: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let base = base_config(settings, guided_area)?;
        let d = TemporalPrior::default();
        let prior = TemporalPrior {
            min_confidence: temporal_min_confidence.unwrap_or(d.min_confidence),
            stride: temporal_stride.unwrap_or(d.stride),
            logit: temporal_logit.unwrap_or(d.logit),
            track_radius: temporal_track_radius.unwrap_or(d.track_radius),
            smoothing: temporal_smoothing.unwrap_or(d.smoothing),
            gate: temporal_gate.unwrap_or(d.gate),
            warm_start: temporal_warm_start.unwrap_or(d.warm_start),
        };
        let stream = model.bind(py).borrow().stream(prior, &base)?;
        Ok(Self {
            model,
            stream: Mutex::new(stream),
            base,
        })
    }

    /// The next frame's `(disparity, confidence)`, with `StereoModel.predict_with_confidence`'s
    /// arguments (`hints`: the frame's own, which take precedence over the previous frame's).
    #[pyo3(signature = (left, right, hints=None, guidance=None, disp_range="auto"))]
    fn predict_with_confidence<'py>(
        &self,
        py: Python<'py>,
        left: PyReadonlyArray3<'py, u8>,
        right: PyReadonlyArray3<'py, u8>,
        hints: Option<PyReadonlyArray2<'py, f32>>,
        guidance: Option<&str>,
        disp_range: &str,
    ) -> PyResult<(Map<'py>, Map<'py>)> {
        let model = self.model.bind(py).borrow();
        let mut stream = self.stream.lock().expect("a frame panicked before");
        let o = model.run(
            py,
            left,
            right,
            hints,
            guidance,
            &self.base,
            true,
            disp_range,
            Some(&mut stream),
        )?;
        Ok(o.with_confidence(py))
    }

    /// Forgets the previous frame (a cut in the video: the next frame runs alone).
    fn reset(&self) {
        self.stream
            .lock()
            .expect("a frame panicked before")
            .forget();
    }
}

/// The geometry of a rectified pair: focal length and principal point in pixels, baseline
/// (depth comes out in its unit) and `doffs` (`Z = f B / (d + doffs)`). `Calibration.read`
/// takes Middlebury calib.txt, KITTI calib_cam_to_cam.txt, OpenCV / ROS YAML or JSON.
#[pyclass(module = "guided_stereo", frozen)]
#[derive(Clone)]
struct Calibration {
    inner: RustCalibration,
}

#[pymethods]
impl Calibration {
    #[new]
    #[pyo3(signature = (focal, baseline, cx, cy, doffs=0.0))]
    fn new(focal: f64, baseline: f64, cx: f64, cy: f64, doffs: f64) -> PyResult<Self> {
        let inner = RustCalibration {
            focal,
            cx,
            cy,
            baseline,
            doffs,
            unit: None,
            format: "Python",
        };
        inner.validate().map_err(invalid)?;
        Ok(Self { inner })
    }

    /// Reads a calibration file, its format detected by content.
    #[staticmethod]
    fn read(path: PathBuf) -> PyResult<Self> {
        Ok(Self {
            inner: RustCalibration::read(&path).map_err(py_err)?,
        })
    }

    #[getter]
    fn focal(&self) -> f64 {
        self.inner.focal
    }
    #[getter]
    fn baseline(&self) -> f64 {
        self.inner.baseline
    }
    #[getter]
    fn cx(&self) -> f64 {
        self.inner.cx
    }
    #[getter]
    fn cy(&self) -> f64 {
        self.inner.cy
    }
    #[getter]
    fn doffs(&self) -> f64 {
        self.inner.doffs
    }
    /// The unit of the baseline as the file states it ("mm", "m"), or None.
    #[getter]
    fn unit(&self) -> Option<&'static str> {
        self.inner.unit
    }

    fn __repr__(&self) -> String {
        let c = &self.inner;
        format!(
            "Calibration(focal={}, baseline={}, cx={}, cy={}, doffs={})",
            c.focal, c.baseline, c.cx, c.cy, c.doffs
        )
    }
}

/// The coloured point cloud of a disparity map: `(xyz, rgb, confidence)` with `xyz` `N x 3`
/// float32 (left camera frame, X right, Y down, Z forward, the baseline's unit), `rgb` `N x 3`
/// uint8 from `left`, and `confidence` `N` float32 when a confidence map is given (else
/// None), for the pixels with a valid disparity and depth at most `max_depth`.
#[pyfunction]
#[pyo3(signature = (disparity, left, calibration, confidence=None, max_depth=None))]
#[allow(clippy::type_complexity)]
fn point_cloud<'py>(
    py: Python<'py>,
    disparity: PyReadonlyArray2<'py, f32>,
    left: PyReadonlyArray3<'py, u8>,
    calibration: &Calibration,
    confidence: Option<PyReadonlyArray2<'py, f32>>,
    max_depth: Option<f64>,
) -> PyResult<(
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray2<u8>>,
    Option<Bound<'py, PyArray1<f32>>>,
)> {
    let (w, h, data) = map_from(&disparity);
    let disp = Disparity::new(w, h, data).map_err(py_err)?;
    let img = image_from(&left, "left")?;
    let conf = confidence
        .map(|c| {
            let (w, h, data) = map_from(&c);
            Confidence::new(w, h, data).map_err(py_err)
        })
        .transpose()?;
    let points = rust_point_cloud(&disp, conf.as_ref(), &img, &calibration.inner, max_depth)
        .map_err(py_err)?;
    let n = points.len();
    let xyz: Vec<f32> = points.iter().flat_map(|p| p.xyz).collect();
    let rgb: Vec<u8> = points.iter().flat_map(|p| p.rgb).collect();
    let c = conf.map(|_| {
        Array1::from_vec(points.iter().map(|p| p.confidence.unwrap_or(0.0)).collect())
            .into_pyarray(py)
    });
    Ok((
        Array2::from_shape_vec((n, 3), xyz)
            .expect("3 per point")
            .into_pyarray(py),
        Array2::from_shape_vec((n, 3), rgb)
            .expect("3 per point")
            .into_pyarray(py),
        c,
    ))
}

/// Reads an image file (PNG) as an `H x W x 3` uint8 RGB array, as the command line does.
#[pyfunction]
fn read_rgb(py: Python<'_>, path: PathBuf) -> PyResult<Bound<'_, numpy::PyArray3<u8>>> {
    let img = guided_stereo::read_rgb(&path).map_err(py_err)?;
    Ok(rgb_array(py, &img))
}

/// Reads a disparity map (KITTI 16-bit PNG, d * 256, or PFM) as `H x W` float32, NaN where
/// invalid.
#[pyfunction]
fn read_disparity(py: Python<'_>, path: PathBuf) -> PyResult<Map<'_>> {
    let d = Disparity::read(&path).map_err(py_err)?;
    Ok(to_2d(py, d.width, d.height, d.data))
}

/// Scores a disparity map against ground truth (NaN / 0 invalid): a dict with epe, bad1 ..
/// bad5, d1 and valid_px, as `guided-stereo eval --json`.
#[pyfunction]
fn metrics<'py>(
    py: Python<'py>,
    disparity: PyReadonlyArray2<'py, f32>,
    ground_truth: PyReadonlyArray2<'py, f32>,
) -> PyResult<Bound<'py, PyAny>> {
    let (w, h, d) = map_from(&disparity);
    let (gw, gh, g) = map_from(&ground_truth);
    let pred = Disparity::new(w, h, d).map_err(py_err)?;
    let gt = Disparity::new(gw, gh, g).map_err(py_err)?;
    let m = evaluate(&pred, &gt, None).map_err(py_err)?;
    py.import("json")?
        .call_method1("loads", (serde_json::to_string(&m).expect("serialisable"),))
}

/// The sparsification curve of a confidence map against ground truth: a dict with kept,
/// epe, oracle, auc, oracle_auc, half_ratio and pixels (20 steps), as `eval --json`.
#[pyfunction]
fn sparsification_curve<'py>(
    py: Python<'py>,
    disparity: PyReadonlyArray2<'py, f32>,
    confidence: PyReadonlyArray2<'py, f32>,
    ground_truth: PyReadonlyArray2<'py, f32>,
) -> PyResult<Bound<'py, PyAny>> {
    let (w, h, d) = map_from(&disparity);
    let (cw, ch, c) = map_from(&confidence);
    let (gw, gh, g) = map_from(&ground_truth);
    let pred = Disparity::new(w, h, d).map_err(py_err)?;
    let conf = Confidence::new(cw, ch, c).map_err(py_err)?;
    let gt = Disparity::new(gw, gh, g).map_err(py_err)?;
    let s = sparsification(&pred, &conf, &gt, 20).map_err(py_err)?;
    py.import("json")?
        .call_method1("loads", (serde_json::to_string(&s).expect("serialisable"),))
}

/// Sets the arithmetic of this process's convolutions, as `--precision`: "fp32" (the
/// default: the same results on every CPU), "bf16" (CPUs with AMX or AVX512-BF16: inputs and
/// weights rounded to bf16, sums in fp32) or "auto" (bf16 with AMX or with AVX512-BF16 on AMD, else fp32). Returns the
/// precision now in use; refused with the reason where bf16 cannot run.
#[pyfunction]
fn set_precision(name: &str) -> PyResult<&'static str> {
    let p: guided_stereo::Precision = name.parse().map_err(py_err)?;
    p.set().map_err(py_err)?;
    Ok(p.name())
}

/// The arithmetic the convolutions run in now: "fp32" or "bf16".
#[pyfunction]
fn precision() -> &'static str {
    guided_stereo::Precision::current().name()
}

/// Sets how this process's fp32 stride-1 3x3x3 convolutions are computed, as `--conv3d`:
/// "auto" (the default: Winograd where it was measured faster, AVX2 CPUs and AVX-512 ones without AMX), "direct" (the
/// direct kernel, the same bits as before Winograd) or "winograd". Returns what now runs
/// ("direct" or "winograd").
#[pyfunction]
fn set_conv3d(name: &str) -> PyResult<&'static str> {
    let a: guided_stereo::Conv3dAlgorithm = name.parse().map_err(py_err)?;
    a.set();
    Ok(guided_stereo::Conv3dAlgorithm::in_effect().name())
}

/// The instruction set the kernels run ("amx", "avx512bf16", "avx512", "avx2" or
/// "portable"): the CPU's widest, capped by `GUIDED_STEREO_ISA`.
#[pyfunction]
fn instruction_set() -> &'static str {
    guided_stereo::Isa::current().name()
}

fn rgb_array<'py>(py: Python<'py>, img: &RgbImage) -> Bound<'py, numpy::PyArray3<u8>> {
    numpy::ndarray::Array3::from_shape_vec((img.height, img.width, 3), img.to_rgb8())
        .expect("3 per pixel")
        .into_pyarray(py)
}

/// A JSON value as the Python object `json.loads` makes of it.
fn py_json<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (v.to_string(),))
}

/// Rectifies a raw pair (`H x W x 3` uint8) with its calibration files (OpenCV
/// stereoCalibrate YAML/XML, Kalibr camchain, ROS camera_info; several files are read as
/// one, in order), as OpenCV's stereoRectify + remap with `alpha`: returns `(left, right,
/// calibration, info)`, the rectified images, the rectified camera, and a dict with R1 R2
/// P1 P2 Q and where the rectification came from.
#[pyfunction]
#[pyo3(signature = (left, right, calib, alpha=0.0))]
#[allow(clippy::type_complexity)]
fn rectify<'py>(
    py: Python<'py>,
    left: PyReadonlyArray3<'py, u8>,
    right: PyReadonlyArray3<'py, u8>,
    calib: Vec<PathBuf>,
    alpha: f64,
) -> PyResult<(
    Bound<'py, numpy::PyArray3<u8>>,
    Bound<'py, numpy::PyArray3<u8>>,
    Calibration,
    Bound<'py, PyAny>,
)> {
    let (l, r) = (image_from(&left, "left")?, image_from(&right, "right")?);
    let rig = RigFile::read(&calib).map_err(py_err)?;
    let rc = Rectifier::new(&rig, l.width, l.height, alpha).map_err(invalid)?;
    let (lr, rr) = py.detach(|| rc.rectify(&l, &r)).map_err(py_err)?;
    Ok((
        rgb_array(py, &lr),
        rgb_array(py, &rr),
        Calibration {
            inner: rc.calibration,
        },
        py_json(py, &rc.summary())?,
    ))
}

/// Whether a pair's rows line up: a dict with `vertical_px` (median |vertical offset| of
/// sparse matches, None with too few), `matches`, `misaligned` (>= 1 px) and `ms`.
#[pyfunction]
#[pyo3(signature = (left, right, max_disp=192))]
fn check_alignment<'py>(
    py: Python<'py>,
    left: PyReadonlyArray3<'py, u8>,
    right: PyReadonlyArray3<'py, u8>,
    max_disp: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let (l, r) = (image_from(&left, "left")?, image_from(&right, "right")?);
    let al = py.detach(|| rust_check_alignment(&l, &r, max_disp));
    let mut v = serde_json::to_value(&al).map_err(|e| invalid(e.to_string()))?;
    v["misaligned"] = serde_json::json!(al.misaligned());
    py_json(py, &v)
}

/// The extension module behind the `guided_stereo` package.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<StereoModel>()?;
    m.add_class::<Sequence>()?;
    m.add_class::<Calibration>()?;
    m.add_function(wrap_pyfunction!(point_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(read_rgb, m)?)?;
    m.add_function(wrap_pyfunction!(rectify, m)?)?;
    m.add_function(wrap_pyfunction!(check_alignment, m)?)?;
    m.add_function(wrap_pyfunction!(read_disparity, m)?)?;
    m.add_function(wrap_pyfunction!(metrics, m)?)?;
    m.add_function(wrap_pyfunction!(sparsification_curve, m)?)?;
    m.add_function(wrap_pyfunction!(set_precision, m)?)?;
    m.add_function(wrap_pyfunction!(precision, m)?)?;
    m.add_function(wrap_pyfunction!(set_conv3d, m)?)?;
    m.add_function(wrap_pyfunction!(instruction_set, m)?)?;
    m.add("GuidedStereoError", m.py().get_type::<GuidedStereoError>())?;
    Ok(())
}
