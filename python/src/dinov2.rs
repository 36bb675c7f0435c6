//! DINOv2 from Python: `d3fields.Dinov2`, the library's `dinov2::Dinov2` (descriptor maps from
//! colour images on the host), numpy in and out.

use std::sync::Arc;

use d3fields::dinov2::{ChannelOrder, Dinov2 as RustDinov2, OnEngine};
use d3fields::VitPrecision;
use numpy::{PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::errors::raise;
use crate::{contiguous, to_numpy, Frame};

/// A DINOv2 ViT/14 with its weights (see `d3fields::dinov2`).
#[pyclass(module = "d3fields")]
pub(crate) struct Dinov2 {
    pub(crate) inner: Arc<RustDinov2>,
}

/// {"embed", "attention", "mlp", "norm"} in seconds.
fn timings_dict<'py>(py: Python<'py>, t: &d3fields::dinov2::Timings) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("embed", t.embed.as_secs_f64())?;
    d.set_item("attention", t.attention.as_secs_f64())?;
    d.set_item("mlp", t.mlp.as_secs_f64())?;
    d.set_item("norm", t.norm.as_secs_f64())?;
    Ok(d)
}

/// `precision` by its name (`VitPrecision::NAMED`: "f32", "f16_weights" or "f16").
fn precision_of(precision: &str) -> PyResult<VitPrecision> {
    VitPrecision::from_name(precision).ok_or_else(|| {
        let names: Vec<String> = VitPrecision::NAMED.iter().map(|(n, _)| format!("'{n}'")).collect();
        let (last, rest) = names.split_last().expect("named precisions");
        raise(format!("precision '{precision}': expected {} or {last}", rest.join(", ")))
    })
}

/// The weights path and precision name of a `dinov2:PATH` or `dinov2-f16:PATH` descriptor
/// source (`d3fields::dinov2::FEATURE_SCHEMES`), None for any other value: the simulator's and
/// the dataset job's `--features`.
#[pyfunction]
pub(crate) fn dinov2_spec(spec: &str) -> Option<(String, &'static str)> {
    d3fields::dinov2::feature_spec(spec).map(|(path, p)| (path.to_string(), p.name()))
}

pub(crate) fn order(bgr: bool) -> ChannelOrder {
    if bgr {
        ChannelOrder::Bgr
    } else {
        ChannelOrder::Rgb
    }
}

/// The models prepared on one engine, each kept with the model it was made from (so the
/// pointer that names it stays that model's).
#[derive(Default)]
pub(crate) struct Prepared {
    models: std::sync::Mutex<Vec<(Arc<RustDinov2>, Arc<OnEngine>)>>,
}

impl Prepared {
    /// `model` on `engine`, prepared at its first use there.
    pub(crate) fn get(&self, py: Python<'_>, engine: &d3fields::Engine, model: &Dinov2) -> PyResult<Arc<OnEngine>> {
        let mut models = self.models.lock().map_err(|_| raise("a call on this engine panicked"))?;
        if let Some((_, on)) = models.iter().find(|(m, _)| Arc::ptr_eq(m, &model.inner)) {
            return Ok(on.clone());
        }
        let inner = model.inner.clone();
        let on = Arc::new(py.detach(|| inner.prepare(engine)).map_err(raise)?);
        models.push((model.inner.clone(), on.clone()));
        Ok(on)
    }
}

/// The pixels of (H, W, 3) uint8 images of one size, and that size.
fn pixels_of(images: &[PyReadonlyArray3<'_, u8>]) -> PyResult<(Vec<Vec<u8>>, [usize; 3])> {
    let Some(first) = images.first() else { return Err(raise("features_batch needs at least one image")) };
    let shape = [first.shape()[0], first.shape()[1], first.shape()[2]];
    let mut pixels = Vec::with_capacity(images.len());
    for (i, img) in images.iter().enumerate() {
        if img.shape() != shape || shape[2] != 3 {
            return Err(raise(format!("image {i} is {:?}: every image must be (H, W, 3) of one size", img.shape())));
        }
        pixels.push(contiguous(img, "image")?.to_vec());
    }
    Ok((pixels, shape))
}

fn arrays<'py>(py: Python<'py>, maps: Vec<d3fields::AttributeMap>) -> PyResult<Vec<Bound<'py, PyAny>>> {
    maps.into_iter()
        .map(|m| {
            let shape = [m.height as usize, m.width as usize, m.channels];
            to_numpy(py, m.data.into_vec(), &shape)
        })
        .collect()
}

/// The maps of `images` computed by a model on an engine, read back.
pub(crate) fn maps_on<'py>(
    py: Python<'py>,
    on: &Arc<OnEngine>,
    images: &[PyReadonlyArray3<'py, u8>],
    bgr: bool,
) -> PyResult<Vec<Bound<'py, PyAny>>> {
    let (pixels, shape) = pixels_of(images)?;
    let on = on.clone();
    let (maps, _) = py
        .detach(move || {
            let refs: Vec<&[u8]> = pixels.iter().map(Vec::as_slice).collect();
            on.features_batch(&refs, shape[1], shape[0], order(bgr))
        })
        .map_err(raise)?;
    arrays(py, maps)
}

impl Dinov2 {
    /// The maps of `images` ((H, W, 3) uint8, one size) as (h, w, C) arrays, run as one batch
    /// with the GIL released, and where the time went.
    fn run<'py>(
        &self,
        py: Python<'py>,
        images: &[PyReadonlyArray3<'py, u8>],
        bgr: bool,
    ) -> PyResult<(Vec<Bound<'py, PyAny>>, d3fields::dinov2::Timings)> {
        let (pixels, shape) = pixels_of(images)?;
        let model = self.inner.clone();
        let (maps, t) = py
            .detach(move || {
                let refs: Vec<&[u8]> = pixels.iter().map(Vec::as_slice).collect();
                model.features_batch(&refs, shape[1], shape[0], order(bgr))
            })
            .map_err(raise)?;
        Ok((arrays(py, maps)?, t))
    }
}

#[pymethods]
impl Dinov2 {
    /// Loads a safetensors file in the authors' or Hugging Face's layout; `precision` is how
    /// engines hold it ("f32", "f16_weights": float16 matrices, "f16": float16 weights and
    /// activations), where it is prepared for one (`engine.features`, `features=model`); the
    /// model's own host calls stay float32.
    #[new]
    #[pyo3(signature = (path, precision = "f32"))]
    fn new(py: Python<'_>, path: std::path::PathBuf, precision: &str) -> PyResult<Self> {
        let precision = precision_of(precision)?;
        let model = py.detach(|| RustDinov2::load(&path)).map_err(raise)?;
        Ok(Self { inner: Arc::new(model.with_precision(precision)) })
    }

    /// A released model's configuration ("vits14", "vitb14", "vitl14", "_reg" variants) with
    /// random weights: for benchmarks where no checkpoint ships.
    #[staticmethod]
    #[pyo3(signature = (name, seed = 0, precision = "f32"))]
    fn random(name: &str, seed: u64, precision: &str) -> PyResult<Self> {
        let precision = precision_of(precision)?;
        let config = RustDinov2::released(name)
            .ok_or_else(|| raise(format!("unknown model '{name}': vits14, vitb14, vitl14 (each also _reg)")))?;
        Ok(Self { inner: Arc::new(RustDinov2::random(config, seed).with_precision(precision)) })
    }

    /// The same model (its weights shared) held by engines at another precision.
    fn with_precision(&self, precision: &str) -> PyResult<Self> {
        Ok(Self { inner: Arc::new(self.inner.with_precision(precision_of(precision)?)) })
    }

    /// "f32", "f16_weights" or "f16": how engines hold the model.
    #[getter]
    fn precision(&self) -> &'static str {
        self.inner.precision().name()
    }

    /// {"width", "depth", "heads", "registers", "weight_bytes"}.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.inner.config();
        let d = PyDict::new(py);
        d.set_item("width", c.width)?;
        d.set_item("depth", c.depth)?;
        d.set_item("heads", c.heads)?;
        d.set_item("registers", c.registers)?;
        d.set_item("weight_bytes", self.inner.weight_bytes())?;
        Ok(d)
    }

    /// The descriptor map (H/10, W/10, C) float32 of an (H, W, 3) uint8 RGB image (`bgr`: feed
    /// it in BGR order, as the public implementation does). With `timings`, returns (map,
    /// {"embed", "attention", "mlp", "norm"} seconds).
    #[pyo3(signature = (image, bgr = false, timings = false))]
    fn features<'py>(
        &self,
        py: Python<'py>,
        image: PyReadonlyArray3<'py, u8>,
        bgr: bool,
        timings: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let shape = image.shape().to_vec();
        if shape[2] != 3 {
            return Err(raise(format!("image must be (H, W, 3) uint8, not {shape:?}")));
        }
        let (mut maps, t) = self.run(py, &[image], bgr)?;
        let arr = maps.pop().ok_or_else(|| raise("no map computed"))?;
        if !timings {
            return Ok(arr);
        }
        Ok((arr, timings_dict(py, &t)?).into_pyobject(py)?.into_any())
    }

    /// The maps of several (H, W, 3) uint8 images of one size, run as one batch (faster than
    /// one by one: every product sees all their tokens). With `timings`, (maps, timings).
    #[pyo3(signature = (images, bgr = false, timings = false))]
    fn features_batch<'py>(
        &self,
        py: Python<'py>,
        images: Vec<PyReadonlyArray3<'py, u8>>,
        bgr: bool,
        timings: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (maps, t) = self.run(py, &images, bgr)?;
        let list = PyList::new(py, maps)?;
        if !timings {
            return Ok(list.into_any());
        }
        Ok((list, timings_dict(py, &t)?).into_pyobject(py)?.into_any())
    }

    /// `frame` with every view's descriptor map computed from its colour image.
    #[pyo3(signature = (frame, bgr = false))]
    fn frame(&self, py: Python<'_>, frame: &Frame, bgr: bool) -> PyResult<Frame> {
        let inner = frame.inner.clone();
        let model = self.inner.clone();
        let f = py.detach(move || model.frame_features(&inner, order(bgr))).map_err(raise)?;
        Ok(Frame { inner: Arc::new(f) })
    }
}
