//! Python bindings of the d3fields engine: numpy in, numpy out.
//!
//! The classes mirror the Rust API: `Engine` (a backend), `Scene` and `Frame` (host data),
//! `Field` (a frame uploaded to the engine, queried at points or on grids), and the capabilities
//! built on it (`associate`, meshes, correspondence). Arrays are checked for dtype, shape and
//! contiguity and rejected with `TypeError`/`ValueError`; results are handed to numpy without a
//! copy; the GIL is released while the engine works.

mod dinov2;
mod planning;
mod rearrange;

use std::sync::{Arc, Mutex};

use d3fields::association::{self, AssociationParams};
use d3fields::correspond;
use d3fields::Workspace;
use d3fields::{AttributeMap, Camera, DepthImage, Frame as RustFrame, InstanceMask, Intrinsics, MaskInstance, View};
use d3fields::{
    BackendChoice, Engine as RustEngine, Field as RustField, FieldParams, Normalization, Outputs, Projection, VoxelGrid,
};
use glam::{Vec2, Vec3};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

mod errors;

use errors::{raise, Failure};

/// A poisoned lock (a call panicked while holding it): a `d3fields.DeviceError`.
fn lock_error(e: impl std::fmt::Display) -> PyErr {
    Failure::device(e).into()
}

/// A contiguous slice of a readonly array, or a ValueError naming the argument.
fn contiguous<'a, T: numpy::Element, D: numpy::ndarray::Dimension>(
    a: &'a numpy::PyReadonlyArray<'_, T, D>,
    name: &str,
) -> PyResult<&'a [T]> {
    // numpy's `as_slice` accepts Fortran order too, whose flat order is not row-major.
    if !a.is_c_contiguous() {
        return Err(PyValueError::new_err(format!("{name} must be C-contiguous (use numpy.ascontiguousarray)")));
    }
    a.as_slice()
        .map_err(|_| PyValueError::new_err(format!("{name} must be C-contiguous (use numpy.ascontiguousarray)")))
}

/// A numpy array of `shape` owning `data` (no copy).
fn to_numpy<'py, T: numpy::Element>(py: Python<'py>, data: Vec<T>, shape: &[usize]) -> PyResult<Bound<'py, PyAny>> {
    let a = PyArray1::from_vec(py, data);
    Ok(a.reshape(shape.to_vec())?.into_any())
}

/// Which engine backs the fields: "auto" (a hardware GPU, else the CPU), "gpu" (hardware,
/// else the software adapter) or "cpu" (the reference).
#[pyclass(module = "d3fields")]
struct Engine {
    engine: RustEngine,
    /// The engine's field: a later `fuse` replaces the earlier one's frame.
    field: Arc<Mutex<RustField>>,
    generation: Arc<Mutex<u64>>,
    /// DINOv2 models prepared on this engine (weights uploaded once), by model.
    models: dinov2::Prepared,
}

#[pymethods]
impl Engine {
    #[new]
    #[pyo3(signature = (backend = "auto"))]
    fn new(py: Python<'_>, backend: &str) -> PyResult<Self> {
        let choice: BackendChoice = backend.parse().map_err(raise)?;
        let engine = py.detach(|| RustEngine::new(choice)).map_err(raise)?;
        let field = RustField::new(&engine, FieldParams::default()).map_err(raise)?;
        Ok(Self {
            engine,
            field: Arc::new(Mutex::new(field)),
            generation: Arc::new(Mutex::new(0)),
            models: dinov2::Prepared::default(),
        })
    }

    /// The backend and adapter: {"name": ..., "kind": "cpu" | "gpu", "note": ...}.
    #[getter]
    fn adapter<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        d.set_item("kind", if self.engine.is_gpu() { "gpu" } else { "cpu" })?;
        d.set_item("software", self.engine.kind() == d3fields::BackendKind::SoftwareGpu)?;
        d.set_item("name", self.engine.describe())?;
        d.set_item("note", self.engine.note())?;
        Ok(d)
    }

    /// Loses the GPU device on purpose, as a driver reset would (fault injection for tests):
    /// every later call on this engine raises `d3fields.DeviceLostError`. Nothing on the CPU
    /// backend.
    fn destroy_device(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.engine.destroy_device()).map_err(raise)
    }

    /// Live GPU device objects: {"buffers", "buffer_bytes", "bind_groups", "pipelines"}, or
    /// None on the CPU backend (to show that long runs do not leak).
    #[getter]
    fn device_objects<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(o) = self.engine.device_objects().map_err(raise)? else { return Ok(None) };
        let d = PyDict::new(py);
        d.set_item("buffers", o.buffers)?;
        d.set_item("buffer_bytes", o.buffer_bytes)?;
        d.set_item("bind_groups", o.bind_groups)?;
        d.set_item("pipelines", o.pipelines)?;
        Ok(Some(d))
    }

    /// The descriptor maps of (H, W, 3) uint8 images of one size computed by `model` (a
    /// `Dinov2`) on this engine (its weights uploaded once per engine), as (H/10, W/10, C)
    /// arrays.
    #[pyo3(signature = (images, model, bgr = false))]
    fn features<'py>(
        &self,
        py: Python<'py>,
        images: Vec<PyReadonlyArray3<'py, u8>>,
        model: &dinov2::Dinov2,
        bgr: bool,
    ) -> PyResult<Bound<'py, PyList>> {
        let on = self.models.get(py, &self.engine, model)?;
        PyList::new(py, dinov2::maps_on(py, &on, &images, bgr)?)
    }

    /// Uploads a frame and returns its field. A later `fuse` on the same engine replaces it.
    /// With `features` (a `Dinov2`), the frame's descriptor maps are computed from its colour
    /// images by that model on this engine (on a GPU they never leave the device; projected
    /// there with `projection`); the frame's own maps, if any, are not used.
    #[pyo3(signature = (frame, mu = 0.02, projection = None, weighted = false, f16 = false, features = None, bgr = false))]
    #[allow(clippy::too_many_arguments, reason = "Python keyword arguments")]
    fn fuse(
        &self,
        py: Python<'_>,
        frame: &Frame,
        mu: f32,
        projection: Option<PyReadonlyArray2<'_, f32>>,
        weighted: bool,
        f16: bool,
        features: Option<PyRef<'_, dinov2::Dinov2>>,
        bgr: bool,
    ) -> PyResult<Field> {
        let model = features.map(|m| self.models.get(py, &self.engine, &m)).transpose()?;
        let projection = match projection {
            Some(p) => {
                let shape = p.shape().to_vec();
                Some(Projection::new(shape[0], shape[1], contiguous(&p, "projection")?.to_vec()).map_err(raise)?)
            }
            None => None,
        };
        let params = FieldParams {
            mu,
            normalization: if weighted { Normalization::Weighted } else { Normalization::Visible },
            store_f16: f16,
            ..Default::default()
        };
        let inner = frame.inner.clone();
        let field = self.field.clone();
        py.detach(move || -> Result<(), Failure> {
            let mut f = field.lock().map_err(Failure::device)?;
            f.set_params(params)?;
            match model {
                Some(m) => {
                    m.upload(&mut f, &inner, dinov2::order(bgr), projection.as_ref())?;
                }
                None => {
                    f.upload_projected(&inner, projection.as_ref())?;
                }
            }
            Ok(())
        })
        .map_err(PyErr::from)?;
        let mut g = self.generation.lock().map_err(lock_error)?;
        *g += 1;
        Ok(Field {
            field: self.field.clone(),
            frame: frame.inner.clone(),
            generation: self.generation.clone(),
            mine: *g,
            last: Mutex::default(),
        })
    }
}

const OUTPUT_NAMES: [&str; 5] = ["dist", "valid", "features", "instance", "color"];

/// The requested output names, checked.
fn outputs_list(outputs: Option<Vec<String>>) -> PyResult<Option<Vec<String>>> {
    if let Some(names) = &outputs {
        if let Some(bad) = names.iter().find(|n| !OUTPUT_NAMES.contains(&n.as_str())) {
            return Err(PyValueError::new_err(format!("unknown output '{bad}', expected one of {OUTPUT_NAMES:?}")));
        }
    }
    Ok(outputs)
}

/// The outputs named (all the frame has when none are).
fn outputs_of(names: Option<&[String]>, info: &d3fields::FrameInfo) -> Outputs {
    let Some(names) = names else { return Outputs::ALL.available_in(info) };
    let has = |n: &str| names.iter().any(|x| x == n);
    Outputs {
        dist: has("dist"),
        valid: has("valid"),
        features: has("features"),
        instance: has("instance"),
        color: has("color"),
    }
}

/// A frame uploaded to an engine: query it at points or on a grid.
#[pyclass(module = "d3fields")]
struct Field {
    field: Arc<Mutex<RustField>>,
    /// The frame it fused (the mesh is extracted near its depth).
    frame: Arc<RustFrame>,
    generation: Arc<Mutex<u64>>,
    mine: u64,
    /// The engine's timings of the last query and the wall time of the whole Rust call.
    last: Mutex<(d3fields::QueryTimings, std::time::Duration)>,
}

impl Field {
    /// Runs `f` on the engine's field with the GIL released, if this field is still current.
    fn with<T: Send>(
        &self,
        py: Python<'_>,
        f: impl FnOnce(&mut RustField) -> Result<T, Failure> + Send,
    ) -> PyResult<T> {
        if *self.generation.lock().map_err(lock_error)? != self.mine {
            return Err(errors::stale_field("this field was replaced by a later Engine.fuse; fuse the frame again"));
        }
        let field = self.field.clone();
        py.detach(move || {
            let mut guard = field.lock().map_err(Failure::device)?;
            f(&mut guard)
        })
        .map_err(PyErr::from)
    }
}

fn output_dict<'py>(py: Python<'py>, out: d3fields::FieldOutput, lead: &[usize]) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let with = |c: usize| lead.iter().copied().chain([c]).collect::<Vec<_>>();
    if let Some(v) = out.dist {
        d.set_item("dist", to_numpy(py, v, lead)?)?;
    }
    if let Some(v) = out.valid {
        d.set_item("valid", to_numpy(py, v, lead)?)?;
    }
    if let Some(v) = out.features {
        d.set_item("features", to_numpy(py, v, &with(out.feature_channels))?)?;
    }
    if let Some(v) = out.instance {
        d.set_item("instance", to_numpy(py, v, &with(out.instance_channels))?)?;
    }
    if let Some(v) = out.color {
        d.set_item("color", to_numpy(py, v, &with(3))?)?;
    }
    Ok(d)
}

fn points_of(points: &Bound<'_, PyAny>) -> PyResult<Vec<Vec3>> {
    Ok(rows_of::<3>(points, "points")?.into_iter().map(Vec3::from).collect())
}

/// The rows of a float32 array of shape (N, D), or a TypeError / ValueError naming `what`.
fn rows_of<const D: usize>(array: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f32; D]>> {
    let a: PyReadonlyArray2<'_, f32> = array
        .extract()
        .map_err(|_| PyTypeError::new_err(format!("{what} must be a float32 array of shape (N, {D})")))?;
    if a.shape()[1] != D {
        return Err(PyValueError::new_err(format!("{what} must have shape (N, {D}), got {:?}", a.shape())));
    }
    Ok(contiguous(&a, what)?.as_chunks::<D>().0.to_vec())
}

#[pymethods]
impl Field {
    /// Fuses the field at (N, 3) float32 points. `outputs` is a list among "dist", "valid",
    /// "features", "instance", "color" (default: all the frame has). Returns a dict of arrays.
    ///
    /// With `out` (a dict of preallocated, C-contiguous arrays: "dist" (N,) float32, "valid"
    /// (N,) bool, "features" (N, C), "instance" (N, M), "color" (N, 3) float32), the outputs it
    /// names are written into those arrays and `out` is returned: nothing is allocated, so a
    /// caller that queries every frame pays for fresh memory once.
    #[pyo3(signature = (points, outputs = None, out = None))]
    fn query<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        outputs: Option<Vec<String>>,
        out: Option<Bound<'py, PyDict>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let pts = points_of(points)?;
        if let Some(out) = out {
            return self.query_into_arrays(py, &pts, outputs, out);
        }
        let names = outputs_list(outputs)?;
        let (out, wall) = self.with(py, |f| {
            let want = outputs_of(names.as_deref(), f.info().ok_or("no frame")?);
            let start = std::time::Instant::now();
            let out = f.query(&pts, want).map_err(Failure::from)?;
            Ok((out, start.elapsed()))
        })?;
        *self.last.lock().map_err(lock_error)? = (out.timings, wall);
        output_dict(py, out, &[pts.len()])
    }

    /// The engine's own time for the last `query`: {"fuse_ms", "readback_ms"} and "rust_ms",
    /// the whole Rust `Field::query` call (output allocation included), to tell the Python
    /// layer's overhead from the engine's work.
    #[getter]
    fn last_timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (t, wall) = *self.last.lock().map_err(lock_error)?;
        let d = PyDict::new(py);
        d.set_item("fuse_ms", t.fuse.as_secs_f64() * 1e3)?;
        d.set_item("readback_ms", t.readback.as_secs_f64() * 1e3)?;
        d.set_item("kernel_ms", t.kernel.map(|k| k.as_secs_f64() * 1e3))?;
        d.set_item("rust_ms", wall.as_secs_f64() * 1e3)?;
        Ok(d)
    }

    /// Fuses the field on the cell centres of a grid over [lower, upper] with cells of `step`;
    /// arrays are shaped (nx, ny, nz[, C]).
    #[pyo3(signature = (lower, upper, step, outputs = None))]
    fn grid<'py>(
        &self,
        py: Python<'py>,
        lower: [f32; 3],
        upper: [f32; 3],
        step: f32,
        outputs: Option<Vec<String>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let grid = VoxelGrid::new(Vec3::from(lower), Vec3::from(upper), step).map_err(raise)?;
        let names = outputs_list(outputs)?;
        let out = self.with(py, |f| {
            let want = outputs_of(names.as_deref(), f.info().ok_or("no frame")?);
            f.query_grid(&grid, want, |_, _| {}).map_err(Failure::from)
        })?;
        output_dict(py, out, &grid.shape())
    }

    /// Marching cubes at level 0 over a grid; returns {"positions" (V, 3), "normals" (V, 3),
    /// "triangles" (F, 3) uint32, "colors" (V, 3) uint8}. `color` is "rgb", "instance" or "pca";
    /// only observed surfaces are meshed unless `closed` (then unseen space counts as outside and
    /// every surface closes about mu behind itself). With `instances`, the dict also holds
    /// "parts": one mesh dict per consistent instance and the background, each with its "id"
    /// (0 = background), faces kept whole (each to the instance most of its vertices pick, as
    /// `d3fields mesh --instances` splits).
    #[pyo3(signature = (lower, upper, step = 0.004, color = "rgb", closed = false, instances = false))]
    #[expect(clippy::too_many_arguments, reason = "the Python keyword arguments")]
    fn mesh<'py>(
        &self,
        py: Python<'py>,
        lower: [f32; 3],
        upper: [f32; 3],
        step: f32,
        color: &str,
        closed: bool,
        instances: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let request = d3fields::mesh::pipeline::MeshRequest {
            step,
            color: color.parse().map_err(raise)?,
            surface: if closed { d3fields::mesh::Surface::Closed } else { d3fields::mesh::Surface::Observed },
            instances,
        };
        // A bad box is refused by `build` before any work (an InputError).
        let workspace = Workspace { min: Vec3::from(lower), max: Vec3::from(upper) };
        let frame = self.frame.clone();
        // The colouring PCA is fitted on the mesh, as by the command line and the demo.
        let colored = self.with(py, move |f| {
            d3fields::mesh::pipeline::build(
                f,
                &frame,
                &workspace,
                &request,
                d3fields::mesh::pipeline::MeshPca::Fit,
                &[],
                |_, _| {},
            )
            .map_err(Failure::from)
        })?;
        let (m, colors, parts) = (colored.mesh, colored.colors, colored.parts);
        let d = mesh_dict(py, &m, colors)?;
        if instances {
            let list = pyo3::types::PyList::empty(py);
            for part in parts {
                let p = mesh_dict(py, &part.mesh, part.colors)?;
                p.set_item("id", part.id)?;
                list.append(p)?;
            }
            d.set_item("parts", list)?;
        }
        Ok(d)
    }

    /// The descriptor at pixel (u, v) of view `view`'s map as this field holds the maps
    /// (bilinear, the fusion's sampling): for maps a model computed on a GPU (`Engine.fuse(...,
    /// features=model)`) only the four cells it reads come back, so a correspondence query's
    /// source needs no map on the host. (C,) float32.
    fn pixel_descriptor<'py>(&self, py: Python<'py>, view: usize, u: f32, v: f32) -> PyResult<Bound<'py, PyAny>> {
        let d = self.with(py, |f| f.pixel_descriptor(view, Vec2::new(u, v)).map_err(Failure::from))?;
        let n = d.len();
        to_numpy(py, d, &[n])
    }

    /// The fused descriptors at (N, 3) points as float16, (N, C): half the memory of the float32
    /// `query(...)["features"]` and, on a GPU, half the device-to-host traffic (summed in
    /// float32, rounded to nearest even).
    fn query_features_f16<'py>(&self, py: Python<'py>, points: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyAny>> {
        let pts = points_of(points)?;
        let (values, c) = self.with(py, |f| {
            let c = f.info().and_then(|i| i.feature_channels).unwrap_or(0);
            f.query_features_f16(&pts).map(|(v, _)| (v, c)).map_err(Failure::from)
        })?;
        to_numpy(py, values, &[pts.len(), c])
    }

    /// GenDP's semantic points of the frame this field holds: every view's observed points
    /// inside `workspace` (default: the default tabletop box), averaged per `voxel` (metres, 0:
    /// none), `count` of them by farthest point sampling, and the field there. Returns a dict:
    /// positions (N, 3) and the named `outputs` (default: all the frame offers) of dist (N,),
    /// similarity (N, K) to the (K, C) `references`, instance (N, I), color (N, 3); plus
    /// candidates (the cloud's size) and timings (seconds: cloud, fps, query, similarity).
    #[pyo3(signature = (count = d3fields::semantic::DEFAULT_COUNT, workspace = None, voxel = d3fields::semantic::DEFAULT_VOXEL, references = None, outputs = None))]
    fn semantic_points<'py>(
        &self,
        py: Python<'py>,
        count: usize,
        workspace: Option<([f32; 3], [f32; 3])>,
        voxel: f32,
        references: Option<PyReadonlyArray2<'py, f32>>,
        outputs: Option<Vec<String>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        use d3fields::semantic::{SampleSettings, SemanticOutputs, SemanticSettings};
        const NAMES: [&str; 4] = ["dist", "similarity", "instance", "color"];
        if let Some(bad) = outputs.iter().flatten().find(|n| !NAMES.contains(&n.as_str())) {
            return Err(raise(format!("unknown semantic output '{bad}', expected one of {NAMES:?}")));
        }
        let refs = match &references {
            Some(r) => contiguous(r, "references")?.to_vec(),
            None => Vec::new(),
        };
        let workspace = workspace
            .map(|(lo, hi)| Workspace { min: Vec3::from(lo), max: Vec3::from(hi) })
            .unwrap_or(d3fields::DEFAULT_WORKSPACE);
        let frame = self.frame.clone();
        let out = self.with(py, move |f| {
            let info = f.info().copied().ok_or(Failure::from(d3fields::FieldError::NoFrame))?;
            let outputs = match &outputs {
                Some(names) => {
                    let has = |n: &str| names.iter().any(|x| x == n);
                    SemanticOutputs {
                        dist: has("dist"),
                        similarity: has("similarity"),
                        instance: has("instance"),
                        color: has("color"),
                    }
                }
                None => SemanticOutputs {
                    dist: true,
                    similarity: !refs.is_empty(),
                    instance: info.instance_channels.is_some(),
                    color: info.has_color,
                },
            };
            let settings =
                SemanticSettings { sample: SampleSettings { count, workspace, voxel }, outputs, references: refs };
            d3fields::semantic::semantic_points(f, &frame, &settings).map_err(Failure::from)
        })?;
        let n = out.positions.len();
        let d = PyDict::new(py);
        let flat: Vec<f32> = out.positions.iter().flat_map(|p| p.to_array()).collect();
        d.set_item("positions", to_numpy(py, flat, &[n, 3])?)?;
        if let Some(v) = out.dist {
            d.set_item("dist", to_numpy(py, v, &[n])?)?;
        }
        if let Some(v) = out.similarity {
            d.set_item("similarity", to_numpy(py, v, &[n, out.references])?)?;
        }
        if let Some(v) = out.instance {
            d.set_item("instance", to_numpy(py, v, &[n, out.instance_channels])?)?;
        }
        if let Some(v) = out.color {
            d.set_item("color", to_numpy(py, v, &[n, 3])?)?;
        }
        d.set_item("candidates", out.candidates)?;
        let t = PyDict::new(py);
        t.set_item("cloud", out.timings.cloud.as_secs_f64())?;
        t.set_item("fps", out.timings.fps.as_secs_f64())?;
        t.set_item("query", out.timings.query.as_secs_f64())?;
        t.set_item("similarity", out.timings.similarity.as_secs_f64())?;
        d.set_item("timings", t)?;
        Ok(d)
    }

    /// Cosine similarity of the fused descriptors at (N, 3) points to a descriptor (C,) → (N,),
    /// or to K reference descriptors (K, C) → (N, K) (K ≤ 32), without materialising the
    /// descriptors; 0 where no view sees a point or its descriptor is zero.
    fn similarity<'py>(
        &self,
        py: Python<'py>,
        descriptor: &Bound<'py, PyAny>,
        points: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let pts = points_of(points)?;
        let (refs, k, single) = if let Ok(a) = descriptor.extract::<PyReadonlyArray1<'py, f32>>() {
            (contiguous(&a, "descriptor")?.to_vec(), 1, true)
        } else if let Ok(a) = descriptor.extract::<PyReadonlyArray2<'py, f32>>() {
            let k = a.shape()[0];
            (contiguous(&a, "descriptor")?.to_vec(), k, false)
        } else {
            return Err(PyTypeError::new_err("descriptor must be a float32 array of shape (C,) or (K, C)"));
        };
        let s = self.with(py, |f| f.similarity(&pts, &refs).map_err(Failure::from))?;
        if single {
            to_numpy(py, s, &[pts.len()])
        } else {
            to_numpy(py, s, &[pts.len(), k])
        }
    }
}

impl Field {
    /// `query(..., out=)`: the named outputs written into the caller's arrays.
    fn query_into_arrays<'py>(
        &self,
        py: Python<'py>,
        pts: &[Vec3],
        outputs: Option<Vec<String>>,
        out: Bound<'py, PyDict>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mut names: Vec<String> = out.keys().iter().map(|k| k.extract::<String>()).collect::<PyResult<_>>()?;
        if let Some(bad) = names.iter().find(|n| !OUTPUT_NAMES.contains(&n.as_str())) {
            return Err(PyValueError::new_err(format!(
                "unknown output '{bad}' in out, expected one of {OUTPUT_NAMES:?}"
            )));
        }
        if let Some(wanted) = outputs_list(outputs)? {
            if let Some(missing) = wanted.iter().find(|w| !names.contains(w)) {
                return Err(PyValueError::new_err(format!("output '{missing}' is asked for but has no array in out")));
            }
            names.retain(|n| wanted.contains(n));
        }
        let get = |name: &str| out.get_item(name).ok().flatten();
        let float = |name: &str| -> PyResult<Option<numpy::PyReadwriteArrayDyn<'py, f32>>> {
            if !names.iter().any(|n| n == name) {
                return Ok(None);
            }
            let a = get(name).ok_or_else(|| PyValueError::new_err(format!("out['{name}'] is missing")))?;
            let a: numpy::PyReadwriteArrayDyn<'py, f32> = a
                .extract()
                .map_err(|_| PyTypeError::new_err(format!("out['{name}'] must be a writeable float32 array")))?;
            if a.shape().first() != Some(&pts.len()) {
                return Err(PyValueError::new_err(format!(
                    "out['{name}'] has shape {:?}, its first dimension must be {}",
                    a.shape(),
                    pts.len()
                )));
            }
            Ok(Some(a))
        };
        let mut dist = float("dist")?;
        let mut features = float("features")?;
        let mut instance = float("instance")?;
        let mut color = float("color")?;
        let mut valid: Option<numpy::PyReadwriteArrayDyn<'py, bool>> = match names.iter().any(|n| n == "valid") {
            true => {
                let a = get("valid").ok_or_else(|| PyValueError::new_err("out['valid'] is missing"))?;
                Some(a.extract().map_err(|_| PyTypeError::new_err("out['valid'] must be a writeable bool array"))?)
            }
            false => None,
        };
        let slices = d3fields::OutputSlices {
            dist: slice_mut(&mut dist, "dist")?,
            valid: slice_mut(&mut valid, "valid")?,
            features: slice_mut(&mut features, "features")?,
            instance: slice_mut(&mut instance, "instance")?,
            color: slice_mut(&mut color, "color")?,
        };
        let wall = std::time::Instant::now();
        let timings = self.with(py, move |f| f.query_slices(pts, slices).map_err(Failure::from))?;
        *self.last.lock().map_err(lock_error)? = (timings, wall.elapsed());
        Ok(out)
    }
}

/// The writeable, C-contiguous slice of an `out=` array.
fn slice_mut<'a, T: numpy::Element>(
    a: &'a mut Option<numpy::PyReadwriteArrayDyn<'_, T>>,
    name: &str,
) -> PyResult<Option<&'a mut [T]>> {
    let err = || PyValueError::new_err(format!("out['{name}'] must be C-contiguous"));
    match a {
        // numpy's `as_slice_mut` accepts Fortran order too, whose flat order is not row-major.
        Some(a) if !a.is_c_contiguous() => Err(err()),
        Some(a) => a.as_slice_mut().map(Some).map_err(|_| err()),
        None => Ok(None),
    }
}

/// All views of one time step.
#[pyclass(module = "d3fields")]
#[derive(Clone)]
struct Frame {
    pub(crate) inner: Arc<RustFrame>,
}

fn intrinsics_of(k: &Bound<'_, PyAny>) -> PyResult<Intrinsics> {
    let values: Vec<f64> = if let Ok(a) = k.extract::<PyReadonlyArray2<'_, f64>>() {
        if a.shape() != [3, 3] {
            return Err(PyValueError::new_err(format!("K must be (3, 3), got {:?}", a.shape())));
        }
        let m = a.as_array();
        vec![m[[0, 0]], m[[1, 1]], m[[0, 2]], m[[1, 2]]]
    } else if let Ok(a) = k.extract::<PyReadonlyArray2<'_, f32>>() {
        if a.shape() != [3, 3] {
            return Err(PyValueError::new_err(format!("K must be (3, 3), got {:?}", a.shape())));
        }
        let m = a.as_array();
        vec![m[[0, 0]] as f64, m[[1, 1]] as f64, m[[0, 2]] as f64, m[[1, 2]] as f64]
    } else {
        k.extract::<Vec<f64>>().map_err(|_| PyTypeError::new_err("K must be a (3, 3) array or [fx, fy, cx, cy]"))?
    };
    let v: [f64; 4] = values
        .try_into()
        .map_err(|v: Vec<f64>| PyValueError::new_err(format!("[fx, fy, cx, cy] has 4 values, got {}", v.len())))?;
    Intrinsics::new(v).map_err(raise)
}

fn matrix4_of(m: &Bound<'_, PyAny>) -> PyResult<[[f64; 4]; 4]> {
    let a: PyReadonlyArray2<'_, f64> = match m.extract::<PyReadonlyArray2<'_, f64>>() {
        Ok(a) => a,
        Err(_) => {
            let a32 = m
                .extract::<PyReadonlyArray2<'_, f32>>()
                .map_err(|_| PyTypeError::new_err("world_to_camera must be a (4, 4) float array"))?;
            let v = a32.as_array().mapv(f64::from);
            return to4(v.shape(), v.iter().copied().collect());
        }
    };
    to4(a.shape(), a.as_array().iter().copied().collect())
}

fn to4(shape: &[usize], v: Vec<f64>) -> PyResult<[[f64; 4]; 4]> {
    if shape != [4, 4] {
        return Err(PyValueError::new_err(format!("world_to_camera must be (4, 4), got {shape:?}")));
    }
    Ok([0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|c| v[r * 4 + c])))
}

fn features_of(f: &Bound<'_, PyAny>) -> PyResult<AttributeMap> {
    let (shape, data) = if let Ok(a) = f.extract::<PyReadonlyArray3<'_, f32>>() {
        (a.shape().to_vec(), contiguous(&a, "features")?.to_vec())
    } else if let Ok(a) = f.extract::<PyReadonlyArray3<'_, half::f16>>() {
        (a.shape().to_vec(), contiguous(&a, "features")?.iter().map(|v| v.to_f32()).collect())
    } else {
        return Err(PyTypeError::new_err("features must be an (h, w, C) float16 or float32 array"));
    };
    Ok(AttributeMap::new(shape[1] as u32, shape[0] as u32, shape[2], data))
}

/// A mask's instance list: [{"id", "label", "confidence" (default 1)}].
fn instances_of(list: &Bound<'_, PyAny>) -> PyResult<Vec<MaskInstance>> {
    list.extract::<Vec<Bound<'_, PyDict>>>()?
        .iter()
        .map(|inst| -> PyResult<MaskInstance> {
            Ok(MaskInstance {
                id: inst.get_item("id")?.ok_or_else(|| PyValueError::new_err("instance needs 'id'"))?.extract()?,
                label: inst
                    .get_item("label")?
                    .ok_or_else(|| PyValueError::new_err("instance needs 'label'"))?
                    .extract()?,
                confidence: inst.get_item("confidence")?.map(|c| c.extract()).transpose()?.unwrap_or(1.0),
            })
        })
        .collect()
}

/// An instance mask from an (H, W) uint8 label array and its instance list (none: empty).
fn mask_of(labels: &PyReadonlyArray2<'_, u8>, instances: Option<&Bound<'_, PyAny>>) -> PyResult<InstanceMask> {
    Ok(InstanceMask {
        width: labels.shape()[1] as u32,
        height: labels.shape()[0] as u32,
        labels: contiguous(labels, "masks")?.to_vec(),
        instances: instances.map(instances_of).transpose()?.unwrap_or_default(),
    })
}

fn view_of(d: &Bound<'_, PyDict>, i: usize) -> PyResult<View> {
    let get = |k: &str| d.get_item(k);
    let depth_obj = get("depth")?.ok_or_else(|| PyValueError::new_err(format!("view {i}: 'depth' is required")))?;
    let depth: PyReadonlyArray2<'_, f32> = depth_obj
        .extract()
        .map_err(|_| PyTypeError::new_err(format!("view {i}: depth must be an (H, W) float32 array in metres")))?;
    let (h, w) = (depth.shape()[0] as u32, depth.shape()[1] as u32);
    let k =
        get("K")?.or(get("intrinsics")?).ok_or_else(|| PyValueError::new_err(format!("view {i}: 'K' is required")))?;
    let e = get("world_to_camera")?
        .ok_or_else(|| PyValueError::new_err(format!("view {i}: 'world_to_camera' is required")))?;
    let camera = Camera::new(intrinsics_of(&k)?, matrix4_of(&e)?, w, h)
        .map_err(|err| PyValueError::new_err(format!("view {i}: {err}")))?;
    let depth = DepthImage::new(w, h, contiguous(&depth, "depth")?.to_vec());
    let color = match get("color")? {
        Some(c) => {
            let a: PyReadonlyArray3<'_, u8> = c
                .extract()
                .map_err(|_| PyTypeError::new_err(format!("view {i}: color must be an (H, W, 3) uint8 array")))?;
            if a.shape()[2] != 3 {
                return Err(PyValueError::new_err(format!(
                    "view {i}: color must have 3 channels, got {:?}",
                    a.shape()
                )));
            }
            Some(AttributeMap {
                width: a.shape()[1] as u32,
                height: a.shape()[0] as u32,
                channels: 3,
                data: contiguous(&a, "color")?.iter().map(|&v| v as f32 / 255.0).collect(),
            })
        }
        None => None,
    };
    let features = get("features")?.map(|f| features_of(&f)).transpose()?;
    let mask = match get("masks")? {
        Some(m) => {
            let a: PyReadonlyArray2<'_, u8> = m
                .extract()
                .map_err(|_| PyTypeError::new_err(format!("view {i}: masks must be an (H, W) uint8 array")))?;
            Some(mask_of(&a, get("instances")?.as_ref())?)
        }
        None => None,
    };
    Ok(View { camera, depth, color, features, mask })
}

#[pymethods]
impl Frame {
    /// A frame from a list of per-view dicts: depth (H, W) float32 metres; K (3, 3) or
    /// [fx, fy, cx, cy]; world_to_camera (4, 4); optional color (H, W, 3) uint8, features
    /// (h, w, C) float16/float32, masks (H, W) uint8 with instances [{"id", "label",
    /// "confidence"}]. With `features` (a `Dinov2`), every view's descriptor map is computed
    /// from its colour image by that model on the host (`bgr`: in BGR order); to keep the maps on
    /// a GPU, pass the model to `Engine.fuse` instead.
    #[staticmethod]
    #[pyo3(signature = (views, features = None, bgr = false))]
    fn from_arrays(
        py: Python<'_>,
        views: &Bound<'_, PyList>,
        features: Option<PyRef<'_, dinov2::Dinov2>>,
        bgr: bool,
    ) -> PyResult<Self> {
        let views = views
            .iter()
            .enumerate()
            .map(|(i, v)| {
                view_of(v.cast::<PyDict>().map_err(|_| PyTypeError::new_err(format!("view {i} must be a dict")))?, i)
            })
            .collect::<PyResult<Vec<_>>>()?;
        let frame = RustFrame::new(views).map_err(raise)?;
        let frame = match features {
            Some(m) => {
                let model = m.inner.clone();
                py.detach(move || model.frame_features(&frame, dinov2::order(bgr))).map_err(raise)?
            }
            None => frame,
        };
        Ok(Self { inner: Arc::new(frame) })
    }

    /// Number of views.
    #[getter]
    fn views(&self) -> usize {
        self.inner.views().len()
    }

    /// Descriptor channels, or None.
    #[getter]
    fn feature_channels(&self) -> Option<usize> {
        self.inner.feature_channels()
    }

    /// The descriptor at pixel (u, v) of view `view` (bilinear in its descriptor map).
    fn pixel_descriptor<'py>(&self, py: Python<'py>, view: usize, u: f32, v: f32) -> PyResult<Bound<'py, PyAny>> {
        let vw =
            self.inner.views().get(view).ok_or_else(|| PyValueError::new_err(format!("view {view} does not exist")))?;
        let map =
            vw.features.as_ref().ok_or_else(|| PyValueError::new_err(format!("view {view} has no descriptors")))?;
        let d = d3fields::correspond::pixel_descriptor(map, (vw.camera.width(), vw.camera.height()), Vec2::new(u, v))
            .map_err(raise)?;
        let n = d.len();
        to_numpy(py, d, &[n])
    }
}

/// A scene folder in the on-disk layout.
#[pyclass(module = "d3fields")]
struct Scene {
    inner: d3fields::scene::Scene,
}

#[pymethods]
impl Scene {
    /// Opens a scene folder.
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<Self> {
        Ok(Self { inner: d3fields::scene::Scene::open(path).map_err(raise)? })
    }

    /// Frames present in every camera.
    #[getter]
    fn frames(&self) -> Vec<usize> {
        self.inner.frames().to_vec()
    }

    /// The workspace box ((min), (max)), or None.
    #[getter]
    fn workspace(&self) -> Option<([f32; 3], [f32; 3])> {
        self.inner.config().workspace.map(|w| (w.min.to_array(), w.max.to_array()))
    }

    /// The fusion truncation `mu` of scene.json (the engine's default when it gives none).
    #[getter]
    fn mu(&self) -> f32 {
        self.inner.field_params().mu
    }

    /// The (camera, frame) depth images missing where another camera has the frame.
    #[getter]
    fn missing_views(&self) -> Vec<(usize, usize)> {
        self.inner.missing_views().to_vec()
    }

    /// Raises InputError naming the missing views when a camera lacks a frame another has.
    fn require_complete(&self) -> PyResult<()> {
        self.inner.require_complete().map_err(raise)
    }

    /// The query labels of scene.json.
    #[getter]
    fn queries(&self) -> Vec<String> {
        self.inner.config().queries.clone()
    }

    /// Loads frame `t`.
    fn frame(&self, py: Python<'_>, t: usize) -> PyResult<Frame> {
        Ok(Frame { inner: Arc::new(py.detach(|| self.inner.frame(t)).map_err(raise)?) })
    }
}

/// Associates a frame's instance masks across views. Returns (instances, frame): a list of
/// {"id", "label", "views": {view: source id}, "voxels", "confidence"} and the frame with
/// consistent masks.
#[pyfunction]
#[pyo3(signature = (frame, labels, workspace = None, voxel = 0.03))]
fn associate<'py>(
    py: Python<'py>,
    frame: &Frame,
    labels: Vec<String>,
    workspace: Option<([f32; 3], [f32; 3])>,
    voxel: f32,
) -> PyResult<(Bound<'py, PyList>, Frame)> {
    let mut params = AssociationParams { voxel, ..Default::default() };
    if let Some((lo, hi)) = workspace {
        params.workspace = Workspace { min: Vec3::from(lo), max: Vec3::from(hi) };
    }
    let a = py.detach(|| association::associate(&frame.inner, &labels, &params)).map_err(raise)?;
    let list = PyList::empty(py);
    for inst in &a.instances {
        let d = PyDict::new(py);
        d.set_item("id", inst.id)?;
        d.set_item("label", &inst.label)?;
        d.set_item(
            "views",
            inst.views.iter().map(|(&v, &s)| (v, s)).collect::<std::collections::BTreeMap<usize, u8>>(),
        )?;
        d.set_item("voxels", inst.voxels)?;
        d.set_item("confidence", inst.confidence)?;
        list.append(d)?;
    }
    Ok((list, Frame { inner: Arc::new(a.apply(&frame.inner).map_err(raise)?) }))
}

/// Precision and recall of a correspondence query at similarity thresholds (supplement Eq. 3,
/// `d3fields pr`'s curve): `similarity` (N,) per point, `positive` (N,) whether each point is
/// within the positives' radius; `thresholds` ascending (default −1 to 1 by 0.01). Returns
/// {"thresholds" (T,), "precision" (T,), "recall" (T,), "auc"}.
#[pyfunction]
#[pyo3(signature = (similarity, positive, thresholds = None))]
fn precision_recall<'py>(
    py: Python<'py>,
    similarity: PyReadonlyArray1<'py, f32>,
    positive: PyReadonlyArray1<'py, bool>,
    thresholds: Option<Vec<f32>>,
) -> PyResult<Bound<'py, PyDict>> {
    let (s, p) = (similarity.as_slice()?, positive.as_slice()?);
    if s.len() != p.len() {
        return Err(PyValueError::new_err(format!(
            "similarity has {} values but positive {}: one each per point",
            s.len(),
            p.len()
        )));
    }
    let thresholds = thresholds.unwrap_or_else(correspond::default_thresholds);
    if thresholds.iter().any(|t| !t.is_finite()) {
        return Err(PyValueError::new_err("thresholds must be finite"));
    }
    let curve = correspond::precision_recall(s, p, &thresholds);
    let d = PyDict::new(py);
    d.set_item("thresholds", PyArray1::from_vec(py, curve.points.iter().map(|x| x.0).collect()))?;
    d.set_item("precision", PyArray1::from_vec(py, curve.points.iter().map(|x| x.1).collect()))?;
    d.set_item("recall", PyArray1::from_vec(py, curve.points.iter().map(|x| x.2).collect()))?;
    d.set_item("auc", curve.auc)?;
    Ok(d)
}

/// The d3fields engine.
#[pymodule]
#[pyo3(name = "d3fields")]
fn d3fields_py(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Engine>()?;
    m.add_class::<Field>()?;
    m.add_class::<Frame>()?;
    m.add_class::<Scene>()?;
    m.add_function(wrap_pyfunction!(associate, m)?)?;
    m.add_function(wrap_pyfunction!(precision_recall, m)?)?;
    m.add_class::<planning::Tracker>()?;
    m.add_class::<planning::Goal>()?;
    m.add_class::<rearrange::Rearranger>()?;
    m.add_class::<dinov2::Dinov2>()?;
    m.add_function(wrap_pyfunction!(dinov2::dinov2_spec, m)?)?;
    m.add_function(wrap_pyfunction!(planning::match_goal, m)?)?;
    m.add_function(wrap_pyfunction!(planning::plan, m)?)?;
    m.add_function(wrap_pyfunction!(planning::plan_pile, m)?)?;
    m.add("FAR", d3fields::FAR)?;
    m.add("__version__", d3fields::VERSION)?;
    m.add("DEFAULT_SEMANTIC_COUNT", d3fields::semantic::DEFAULT_COUNT)?;
    // As the decimal it is written as (0.005), not its float32 widened.
    m.add("DEFAULT_SEMANTIC_VOXEL", (f64::from(d3fields::semantic::DEFAULT_VOXEL) * 1e6).round() / 1e6)?;
    Ok(())
}

/// A mesh as the dict `Field.mesh` returns: positions, normals, triangles, colours.
fn mesh_dict<'py>(py: Python<'py>, m: &d3fields::mesh::Mesh, colors: Vec<[u8; 3]>) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let v = m.positions.len();
    d.set_item(
        "positions",
        to_numpy(py, m.positions.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>(), &[v, 3])?,
    )?;
    d.set_item("normals", to_numpy(py, m.normals.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>(), &[v, 3])?)?;
    d.set_item(
        "triangles",
        to_numpy(py, m.triangles.iter().flatten().copied().collect::<Vec<u32>>(), &[m.triangles.len(), 3])?,
    )?;
    d.set_item("colors", to_numpy(py, colors.into_iter().flatten().collect::<Vec<u8>>(), &[v, 3])?)?;
    Ok(d)
}
