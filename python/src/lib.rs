//! # edmpose-python: the `edmpose._edmpose` extension module
//!
//! The compiled core of the Python package: an `Estimator` over the `edmpose` library that
//! takes numpy arrays (keypoints `(K, 2)` float64 with NaN rows for missing ones, a `(H, W)`
//! bool mask, a `4×4` `camera_from_base`) and returns the estimate as the JSON text of
//! [`edmpose::EstimateRecord`] (what `edmpose estimate --json` prints), which the Python layer
//! (`python/edmpose/__init__.py`) turns into a dict with numpy arrays. Shapes and dtypes are
//! normalised there; every value check is the library's, so Python and the CLI give the same
//! messages. The GIL is released while estimating; a panic never crosses into Python (it
//! becomes a `RuntimeError`); input errors are `ValueError`, the environment's and internal
//! ones `RuntimeError`.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::Mutex;

use edmpose::frame::{isometry_from_matrix, read_mask, LoadedFrame};
use edmpose::geometry::PinholeIntrinsics;
use edmpose::render::BackendKind;
use edmpose::{Error, ErrorClass, Estimate, EstimateRecord, Estimator, EstimatorConfig, Robot};
use nalgebra::{Isometry3, Vector2};
use numpy::ndarray::Array2;
use numpy::{PyArray2, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// An edmpose error as the Python exception of its class.
fn to_py(e: Error) -> PyErr {
    let message = error_chain(&e);
    match e.class() {
        ErrorClass::Input => PyValueError::new_err(message),
        ErrorClass::Environment | ErrorClass::Internal => PyRuntimeError::new_err(message),
    }
}

/// The error and its causes, one line.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut message = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !message.contains(&text) {
            message.push_str(": ");
            message.push_str(&text);
        }
        source = s.source();
    }
    message
}

/// Run `f` without the GIL, turning a panic into a `RuntimeError`.
fn guarded<T: Send>(py: Python<'_>, f: impl FnOnce() -> Result<T, Error> + Send) -> PyResult<T> {
    py.detach(|| match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(to_py(e)),
        Err(panic) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            Err(PyRuntimeError::new_err(format!(
                "internal error (a bug in edmpose, please report it with its input): {what}"
            )))
        }
    })
}

/// The estimator and the previous estimate tracking warm-starts from.
struct State {
    estimator: Estimator,
    previous: Option<Estimate>,
}

/// The compiled estimator. Use `edmpose.Estimator` (the Python class around it).
#[pyclass(name = "Estimator", module = "edmpose._edmpose", frozen)]
struct CoreEstimator {
    state: Mutex<State>,
    joint_names: Vec<String>,
    keypoint_names: Vec<String>,
    held_joint_names: Vec<String>,
    urdf: String,
}

/// The evidence of one call, owned (converted from numpy under the GIL).
struct Evidence {
    pixels: Vec<Option<Vector2<f64>>>,
    intrinsics: PinholeIntrinsics,
    mask: Option<Vec<bool>>,
    camera_from_base: Option<Isometry3<f64>>,
}

impl Evidence {
    fn read(
        keypoints: PyReadonlyArray2<'_, f64>,
        intrinsics: [f64; 4],
        image_size: (u32, u32),
        mask: Option<PyReadonlyArray2<'_, bool>>,
        camera_from_base: Option<PyReadonlyArray2<'_, f64>>,
    ) -> PyResult<Self> {
        let k = keypoints.as_array();
        if k.ncols() != 2 {
            return Err(PyValueError::new_err(format!(
                "keypoints must have shape (K, 2), got {:?}",
                k.shape()
            )));
        }
        // A row of two NaNs is a missing keypoint; any other non-finite value is passed on
        // for the library to name.
        let pixels = k
            .rows()
            .into_iter()
            .map(|r| (!(r[0].is_nan() && r[1].is_nan())).then(|| Vector2::new(r[0], r[1])))
            .collect();
        let [fx, fy, cx, cy] = intrinsics;
        let (width, height) = image_size;
        let mask = match mask {
            None => None,
            Some(m) => {
                let m = m.as_array();
                if m.shape() != [height as usize, width as usize] {
                    return Err(PyValueError::new_err(format!(
                        "mask has shape {:?}, the image is {width}×{height} (expected ({height}, \
                         {width}))",
                        m.shape()
                    )));
                }
                Some(m.iter().copied().collect())
            }
        };
        let camera_from_base = match camera_from_base {
            None => None,
            Some(c) => Some(pose_from(&c.as_array())?),
        };
        Ok(Self {
            pixels,
            intrinsics: PinholeIntrinsics {
                fx,
                fy,
                cx,
                cy,
                width,
                height,
            },
            mask,
            camera_from_base,
        })
    }

    fn observation(&self) -> edmpose::Observation<'_> {
        edmpose::Observation {
            pixels: &self.pixels,
            intrinsics: &self.intrinsics,
            mask: self.mask.as_deref(),
            camera_from_base: self.camera_from_base,
        }
    }
}

/// A rigid 4×4 (the pose files' check: finite, last row `0 0 0 1`, a rotation).
fn pose_from(m: &numpy::ndarray::ArrayView2<'_, f64>) -> PyResult<Isometry3<f64>> {
    if m.shape() != [4, 4] {
        return Err(PyValueError::new_err(format!(
            "camera_from_base must be a 4×4 matrix, got shape {:?}",
            m.shape()
        )));
    }
    let m = nalgebra::Matrix4::from_fn(|i, j| m[(i, j)]);
    match edmpose::dataset::rigid_problem(&m) {
        Some(problem) => Err(PyValueError::new_err(format!("camera_from_base {problem}"))),
        None => Ok(isometry_from_matrix(&m)),
    }
}

/// The record of `est` as JSON text, its total time the estimator's own.
fn record_json(estimator: &Estimator, est: &Estimate, total_ms: f64) -> Result<String, Error> {
    let mut record = EstimateRecord::new(estimator, est);
    record.timing_ms.total = total_ms;
    serde_json::to_string(&record).map_err(|e| Error::Input(format!("serializing: {e}")))
}

#[pymethods]
impl CoreEstimator {
    #[new]
    #[pyo3(signature = (urdf, iterations, renderer, keypoints=None, weights=None, camera_above_base=true))]
    fn new(
        py: Python<'_>,
        urdf: PathBuf,
        iterations: usize,
        renderer: &str,
        keypoints: Option<PathBuf>,
        weights: Option<PathBuf>,
        camera_above_base: bool,
    ) -> PyResult<Self> {
        let backend: BackendKind = renderer.parse().map_err(|_| {
            PyValueError::new_err(format!(
                "renderer={renderer:?}: expected \"auto\", \"gpu\" or \"cpu\""
            ))
        })?;
        let mut config = EstimatorConfig::new(urdf.clone());
        config.keypoints = keypoints;
        config.weights = weights;
        config.iterations = iterations;
        config.camera_above_base = camera_above_base;
        config.refine.renderer = backend;
        let estimator = guarded(py, move || Estimator::new(config))?;
        let model = &estimator.robot().model;
        let joint_names = model.joints().iter().map(|j| j.name.clone()).collect();
        let held_joint_names = model.held_joints().iter().map(|h| h.name.clone()).collect();
        let keypoint_names = estimator.robot().keypoint_names();
        Ok(Self {
            state: Mutex::new(State {
                estimator,
                previous: None,
            }),
            joint_names,
            keypoint_names,
            held_joint_names,
            urdf: urdf.display().to_string(),
        })
    }

    /// One estimate, as JSON text: from the initializer (forgetting the tracked state), or
    /// with `track` warm-started from the previous call's estimate (from the initializer when
    /// there is none).
    #[pyo3(signature = (keypoints, intrinsics, image_size, mask=None, camera_from_base=None, track=false))]
    #[allow(clippy::too_many_arguments)]
    fn estimate(
        &self,
        py: Python<'_>,
        keypoints: PyReadonlyArray2<'_, f64>,
        intrinsics: [f64; 4],
        image_size: (u32, u32),
        mask: Option<PyReadonlyArray2<'_, bool>>,
        camera_from_base: Option<PyReadonlyArray2<'_, f64>>,
        track: bool,
    ) -> PyResult<String> {
        let evidence = Evidence::read(keypoints, intrinsics, image_size, mask, camera_from_base)?;
        self.run(py, evidence, track)
    }

    /// Forget the tracked state: the next `track` starts from the initializer.
    fn reset(&self) -> PyResult<()> {
        self.lock()?.previous = None;
        Ok(())
    }

    #[getter]
    fn joint_names(&self) -> Vec<String> {
        self.joint_names.clone()
    }

    #[getter]
    fn keypoint_names(&self) -> Vec<String> {
        self.keypoint_names.clone()
    }

    #[getter]
    fn held_joint_names(&self) -> Vec<String> {
        self.held_joint_names.clone()
    }

    #[getter]
    fn urdf(&self) -> String {
        self.urdf.clone()
    }

    /// The renderer's adapter once built (None before the first refinement).
    #[getter]
    fn renderer(&self) -> PyResult<Option<String>> {
        Ok(self.lock()?.estimator.adapter())
    }
}

impl CoreEstimator {
    fn lock(&self) -> PyResult<std::sync::MutexGuard<'_, State>> {
        self.state.lock().map_err(|_| {
            PyRuntimeError::new_err(
                "this Estimator failed inside an earlier call (a bug, reported then); build a \
                 new one",
            )
        })
    }

    fn run(&self, py: Python<'_>, evidence: Evidence, track: bool) -> PyResult<String> {
        let state = &self.state;
        guarded(py, move || {
            // Waits while another thread uses this estimator (the GIL is released).
            let mut guard = state.lock().map_err(|_| {
                Error::Input("this Estimator failed inside an earlier call; build a new one".into())
            })?;
            let State {
                estimator,
                previous,
            } = &mut *guard;
            let started = std::time::Instant::now();
            let obs = evidence.observation();
            match (track, previous.as_mut()) {
                (true, Some(state)) => estimator.track_into(&obs, state)?,
                _ => {
                    let mut fresh = previous.take().unwrap_or_default();
                    estimator.estimate_into(&obs, &mut fresh)?;
                    *previous = Some(fresh);
                }
            }
            let total_ms = started.elapsed().as_secs_f64() * 1e3;
            record_json(estimator, previous.as_ref().expect("just set"), total_ms)
        })
    }
}

/// Read a DREAM frame (`NNNNNN.json` with `_camera_settings.json` beside it) for `robot`'s
/// keypoint map: a dict of numpy arrays.
#[pyfunction]
#[pyo3(signature = (path, urdf, keypoints=None, camera=None))]
fn read_frame<'py>(
    py: Python<'py>,
    path: PathBuf,
    urdf: PathBuf,
    keypoints: Option<PathBuf>,
    camera: Option<PathBuf>,
) -> PyResult<Bound<'py, PyDict>> {
    struct Read {
        names: Vec<String>,
        joint_names: Vec<String>,
        pixels: Vec<Option<Vector2<f64>>>,
        intrinsics: PinholeIntrinsics,
        mask: Option<Vec<bool>>,
        truth_pose: Option<[[f64; 4]; 4]>,
        truth_joints: Option<Vec<f64>>,
        name: String,
    }
    let read = guarded(py, move || {
        let robot = Robot::load(&urdf, keypoints.as_deref())?;
        let frame = LoadedFrame::read(&robot, &path, camera.as_deref())?;
        let mask_path = frame.frame.mask_path();
        let mask = if mask_path.exists() {
            Some(read_mask(&mask_path, &frame.intrinsics)?)
        } else {
            None
        };
        Ok(Read {
            names: robot.keypoint_names(),
            joint_names: robot
                .model
                .joints()
                .iter()
                .map(|j| j.name.clone())
                .collect(),
            pixels: frame.pixels.clone(),
            intrinsics: frame.intrinsics,
            mask,
            truth_pose: frame
                .true_camera_from_base(&robot)
                .ok()
                .map(|p| edmpose::frame::matrix_rows(&p)),
            truth_joints: frame.true_joints(&robot).ok(),
            name: path
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default(),
        })
    })?;
    let k = &read.intrinsics;
    let out = PyDict::new(py);
    let kp = Array2::from_shape_fn((read.pixels.len(), 2), |(i, j)| {
        read.pixels[i].map_or(f64::NAN, |p| p[j])
    });
    out.set_item("name", &read.name)?;
    out.set_item("keypoints", PyArray2::from_owned_array(py, kp))?;
    out.set_item("keypoint_names", &read.names)?;
    let intr = Array2::from_shape_vec(
        (3, 3),
        vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
    )
    .expect("3×3");
    out.set_item("intrinsics", PyArray2::from_owned_array(py, intr))?;
    out.set_item("image_size", (k.width, k.height))?;
    match read.mask {
        Some(m) => {
            let m = Array2::from_shape_vec((k.height as usize, k.width as usize), m)
                .expect("mask of the image's size");
            out.set_item("mask", PyArray2::from_owned_array(py, m))?;
        }
        None => out.set_item("mask", py.None())?,
    }
    match read.truth_pose {
        Some(rows) => {
            let m = Array2::from_shape_fn((4, 4), |(i, j)| rows[i][j]);
            out.set_item("camera_from_base", PyArray2::from_owned_array(py, m))?;
        }
        None => out.set_item("camera_from_base", py.None())?,
    }
    match read.truth_joints {
        Some(q) => {
            let joints = PyDict::new(py);
            for (n, v) in read.joint_names.iter().zip(q) {
                joints.set_item(n, v)?;
            }
            out.set_item("joints", joints)?;
        }
        None => out.set_item("joints", py.None())?,
    }
    Ok(out)
}

/// The shipped default robot's URDF (the Franka Panda), as the CLI finds it.
#[pyfunction]
fn default_robot_urdf() -> String {
    edmpose::default_robot_urdf().display().to_string()
}

/// The folder of shipped assets, as the CLI finds it (`$EDMPOSE_ASSETS`, …).
#[pyfunction]
fn assets_dir() -> String {
    edmpose::assets_dir().display().to_string()
}

#[pymodule]
fn _edmpose(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<CoreEstimator>()?;
    m.add_function(wrap_pyfunction!(read_frame, m)?)?;
    m.add_function(wrap_pyfunction!(default_robot_urdf, m)?)?;
    m.add_function(wrap_pyfunction!(assets_dir, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
