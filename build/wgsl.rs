//! Checking WGSL kernels with naga, shared by `build.rs` (which fails the build on an error) and
//! `tests/shader_build.rs` (which checks that the diagnostics point at the right file and line).
//!
//! A kernel is composed as the kernel's own text followed by its library parts:
//! `shaders/reduce.wgsl` (workgroup tree reductions) when the kernel declares `const
//! REDUCE_WG`, then `shaders/common.wgsl` (WGSL module-scope declarations may come in any
//! order), so a diagnostic inside the kernel carries the kernel file's own line numbers. Each
//! part is checked on its own first, so an error in it is reported against it, not against
//! whichever kernel is compiled; an error that only the composition shows (a name defined in
//! two files) is reported with the composed lines mapped back to the files.

#![allow(
    unreachable_pub,
    dead_code,
    reason = "included by build.rs and by tests/shader_build.rs, each of which uses part of it"
)]

use naga::valid::{Capabilities, ValidationFlags, Validator};

/// Validation capabilities every kernel may use: `unpack2x16float` needs
/// `SHADER_FLOAT16_IN_FLOAT32`; the GPU backend checks the adapter has it (wgpu's downlevel flag
/// `SHADER_F16_IN_F32`) before using the float16 path.
pub fn capabilities() -> Capabilities {
    Capabilities::SHADER_FLOAT16_IN_FLOAT32
}

/// The composed source of a kernel: its own text, then each library part's, newline-separated.
pub fn compose_parts(kernel: &str, parts: &[(&str, &str)]) -> String {
    let mut composed = kernel.to_string();
    for (_, text) in parts {
        composed.push('\n');
        composed.push_str(text);
    }
    composed
}

/// The library parts a kernel is composed with, in order: `reduce` (the workgroup tree
/// reductions) when the kernel declares `const REDUCE_WG` (the workgroup size they are sized
/// by), then `common`.
pub fn parts_for<'a>(kernel: &str, reduce: (&'a str, &'a str), common: (&'a str, &'a str)) -> Vec<(&'a str, &'a str)> {
    let declares = kernel.lines().any(|l| l.trim_start().starts_with("const REDUCE_WG"));
    if declares {
        vec![reduce, common]
    } else {
        vec![common]
    }
}

/// A diagnostic for an error at byte `offset` of `composed` (the kernel's text, then each
/// part's after a newline), rendered by `emit`. Inside the kernel it carries the kernel's own
/// line numbers; past it (an error only the composition has, such as a name two files define)
/// the lines are mapped back to the parts in a note.
fn blame(
    composed: &str,
    kernel: (&str, &str),
    parts: &[(&str, &str)],
    offset: Option<usize>,
    emit: impl Fn(&str, &str) -> String,
) -> String {
    let (kernel_path, kernel_text) = kernel;
    match offset {
        Some(at) if at > kernel_text.len() => {
            let k = kernel_text.lines().count();
            let mut notes = vec![format!("lines 1–{k} are {kernel_path}'s")];
            let mut start = kernel_text.len() + 1;
            for (i, (path, text)) in parts.iter().enumerate() {
                // Lines before the part's first: L − before is the part's own line.
                let before = composed[..start].matches('\n').count();
                if i + 1 == parts.len() {
                    notes.push(format!("line L > {before} is line L − {before} of {path}"));
                } else {
                    let last = before + text.lines().count();
                    notes.push(format!("lines {}–{last} are line L − {before} of {path}", before + 1));
                }
                start += text.len() + 1;
            }
            let names: Vec<&str> = parts.iter().map(|(p, _)| *p).collect();
            format!(
                "{kernel_path} composed with {}: {}\n{}",
                names.join(" and "),
                notes.join(", "),
                emit(composed, &format!("{kernel_path}+{}", names.join("+")))
            )
        }
        _ => emit(composed, kernel_path),
    }
}

/// Parses and validates `source` (a whole module) labelled `path`.
fn check_module(source: &str, path: &str) -> Result<naga::Module, String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string_with_path(source, path))?;
    Validator::new(ValidationFlags::all(), capabilities())
        .validate(&module)
        .map_err(|e| e.emit_to_string_with_path(source, path))?;
    Ok(module)
}

/// Checks `common.wgsl` on its own.
pub fn check_common(path: &str, common: &str) -> Result<naga::Module, String> {
    check_module(common, path)
}

/// Checks a kernel composed with `common`; the composed source and its module, or a
/// diagnostic that names the file and line the error is in.
pub fn check_kernel(
    kernel_path: &str,
    kernel: &str,
    common_path: &str,
    common: &str,
) -> Result<(String, naga::Module), String> {
    check_common(common_path, common)?;
    check_composed(kernel_path, kernel, &[(common_path, common)])
}

/// Checks `reduce.wgsl` on its own, as a kernel of `REDUCE_WG` = 64 threads would compose it,
/// so an error in it is reported against it.
pub fn check_reduce(path: &str, reduce: &str) -> Result<naga::Module, String> {
    let stub = "const REDUCE_WG: u32 = 64u;";
    check_composed("(a 64-thread kernel)", stub, &[(path, reduce)]).map(|(_, m)| m)
}

/// Checks a kernel composed with its library `parts` (each already checked on its own); the
/// composed source and its module, or a diagnostic that names the file and line the error is
/// in.
pub fn check_composed(
    kernel_path: &str,
    kernel: &str,
    parts: &[(&str, &str)],
) -> Result<(String, naga::Module), String> {
    let source = compose_parts(kernel, parts);
    let module = match naga::front::wgsl::parse_str(&source) {
        Ok(m) => m,
        Err(e) => {
            let at = e.location(&source).map(|l| l.offset as usize);
            return Err(blame(&source, (kernel_path, kernel), parts, at, |s, p| e.emit_to_string_with_path(s, p)));
        }
    };
    if let Err(e) = Validator::new(ValidationFlags::all(), capabilities()).validate(&module) {
        let at = e.location(&source).map(|l| l.offset as usize);
        return Err(blame(&source, (kernel_path, kernel), parts, at, |s, p| e.emit_to_string_with_path(s, p)));
    }
    Ok((source, module))
}

/// One member of a struct as naga lays it out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MemberLayout {
    /// Its name.
    pub name: String,
    /// Byte offset.
    pub offset: u32,
    /// Byte size of its type.
    pub size: u32,
}

/// Every named struct of a module: name, size and members.
pub fn struct_layouts(module: &naga::Module) -> Result<Vec<(String, u32, Vec<MemberLayout>)>, String> {
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).map_err(|e| format!("layout: {e}"))?;
    let mut out = Vec::new();
    for (handle, ty) in module.types.iter() {
        if let (Some(name), naga::TypeInner::Struct { members, .. }) = (&ty.name, &ty.inner) {
            let members = members
                .iter()
                .map(|m| MemberLayout {
                    name: m.name.clone().unwrap_or_default(),
                    offset: m.offset,
                    size: layouter[m.ty].size,
                })
                .collect();
            out.push((name.clone(), layouter[handle].size, members));
        }
    }
    Ok(out)
}
