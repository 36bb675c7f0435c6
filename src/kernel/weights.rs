//! A small network's named float32 tensors checked against the shapes its kernel reads (the
//! learned push model, `kernel::push_net`, and the learned pile model, `kernel::pile`).

/// What is wrong with one tensor; each model's error names the tensor and its model.
#[derive(Debug)]
pub(crate) enum TensorFault {
    /// Not in the file.
    Missing,
    /// Another shape than `want`.
    Shape {
        /// Its shape.
        got: Vec<usize>,
        /// The shape wanted (a bias as a vector).
        want: Vec<usize>,
    },
    /// A NaN or infinite value.
    NonFinite,
}

/// `impl $error { fn of(name, TensorFault) -> Self }` for a model's error enum with the
/// variants `Missing(name)`, `Shape { name, got, want }` and `NonFinite(name)`: the fault of
/// [`checked`] named by its tensor.
macro_rules! tensor_fault_of {
    ($error:ident) => {
        impl $error {
            fn of(name: &'static str, fault: super::weights::TensorFault) -> Self {
                use super::weights::TensorFault as F;
                match fault {
                    F::Missing => Self::Missing(name),
                    F::Shape { got, want } => Self::Shape { name, got, want },
                    F::NonFinite => Self::NonFinite(name),
                }
            }
        }
    };
}
pub(crate) use tensor_fault_of;

/// The values of `found` (shape, values) if it has `shape` (`[rows, cols]`; a bias `[n, 1]` may
/// come as the vector `[n]`) and only finite values.
pub(crate) fn checked<'a>(
    found: Option<(&'a [usize], &'a [f32])>,
    shape: [usize; 2],
) -> Result<&'a [f32], TensorFault> {
    let (got, values) = found.ok_or(TensorFault::Missing)?;
    let as_vector = shape[1] == 1 && got == [shape[0]];
    if !(got == shape || as_vector) || values.len() != shape[0] * shape[1] {
        let want = if shape[1] == 1 { vec![shape[0]] } else { shape.to_vec() };
        return Err(TensorFault::Shape { got: got.to_vec(), want });
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(TensorFault::NonFinite);
    }
    Ok(values)
}
