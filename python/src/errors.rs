//! Engine errors as Python exceptions by kind: every Rust error of the crate has a `kind()`
//! ([`ErrorKind`]), and each kind is one subclass of `d3fields.Error` (`python/d3fields/errors.py`):
//! `InputError` (also a `ValueError`), `UnsupportedError`, `DeviceLostError`,
//! `MemoryBudgetError` (also a `MemoryError`) and `DeviceError`.

use d3fields::ErrorKind;
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;

/// An error with its kind, made where the Rust error is known (also without the GIL, inside a
/// detached call) and raised as its exception once the interpreter is held again.
#[derive(Debug)]
pub(crate) struct Failure {
    kind: ErrorKind,
    message: String,
}

impl Failure {
    /// A failure of the engine's own state (a poisoned lock): a `DeviceError`.
    pub(crate) fn device(message: impl std::fmt::Display) -> Self {
        Self { kind: ErrorKind::Device, message: message.to_string() }
    }
}

/// A Rust error that knows its [`ErrorKind`].
pub(crate) trait Kinded: std::fmt::Display {
    /// Its kind (input unless the type says otherwise).
    fn kind(&self) -> ErrorKind {
        ErrorKind::Input
    }
}

macro_rules! kinded_by_method {
    ($($t:ty),*) => { $(impl Kinded for $t { fn kind(&self) -> ErrorKind { <$t>::kind(self) } })* };
}
kinded_by_method!(
    d3fields::FieldError,
    d3fields::GpuError,
    d3fields::plan::PlanError,
    d3fields::tracking::TrackError,
    d3fields::rearrange::RearrangeError,
    d3fields::keypoints::KeypointError,
    d3fields::mesh::pipeline::MeshError,
    d3fields::mesh::PcaError,
    d3fields::semantic::SemanticError,
    d3fields::dinov2::Dinov2Error,
    d3fields::ParseError
);

// Errors with no engine state in them: always the caller's input.
impl Kinded for String {}
impl Kinded for &str {}
impl Kinded for d3fields::scene::SceneError {}
impl Kinded for d3fields::GoalError {}
impl Kinded for d3fields::FrameError {}
impl Kinded for d3fields::GeometryError {}
impl Kinded for d3fields::association::AssociationError {}
impl Kinded for d3fields::correspond::CorrespondError {}

impl<E: Kinded> From<E> for Failure {
    fn from(e: E) -> Self {
        Self { kind: e.kind(), message: e.to_string() }
    }
}

/// The `d3fields.errors` class a kind raises.
fn class_name(kind: ErrorKind) -> &'static str {
    match kind {
        ErrorKind::Input => "InputError",
        ErrorKind::Unsupported => "UnsupportedError",
        ErrorKind::DeviceLost => "DeviceLostError",
        ErrorKind::OverBudget => "MemoryBudgetError",
        _ => "DeviceError",
    }
}

impl From<Failure> for PyErr {
    fn from(f: Failure) -> Self {
        exception(class_name(f.kind), f.message)
    }
}

/// An instance of the `d3fields.errors` class `name` with `message`.
fn exception(name: &str, message: String) -> PyErr {
    Python::attach(|py| {
        let made = py
            .import("d3fields.errors")
            .and_then(|m| m.getattr(name))
            .and_then(|class| class.call1((message.clone(),)));
        match made {
            Ok(exception) => PyErr::from_value(exception),
            // The package's Python half is missing (the extension imported on its own).
            Err(_) => PyRuntimeError::new_err(message),
        }
    })
}

/// A `d3fields.StaleFieldError`: a field handle used after a later `Engine.fuse` replaced its
/// frame (the bindings' own state, not an engine error kind).
pub(crate) fn stale_field(message: &str) -> PyErr {
    exception("StaleFieldError", message.to_string())
}

/// A Rust error raised as its kind's exception.
pub(crate) fn raise(e: impl Kinded) -> PyErr {
    Failure::from(e).into()
}
