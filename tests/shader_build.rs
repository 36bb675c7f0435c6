//! The build-time shader check (`build/wgsl.rs`, run by `build.rs`): a broken kernel fails with
//! a diagnostic that names the file and the line the error is in, whether it is in the kernel
//! or in `common.wgsl`.

#[path = "../build/wgsl.rs"]
mod wgsl;

const COMMON: &str =
    "// common\nstruct Camera {\n    row0: vec4<f32>,\n}\n\nfn helper(x: f32) -> f32 {\n    return x * 2.0;\n}\n";

#[test]
fn an_error_in_a_kernel_is_reported_at_the_kernel_line() {
    let kernel = "// a kernel\n\n@compute @workgroup_size(64)\nfn main() {\n    let y = helper(1.0);\n    let z = undefined_name + y;\n}\n";
    let e = wgsl::check_kernel("shaders/k.wgsl", kernel, "shaders/common.wgsl", COMMON).unwrap_err();
    assert!(e.contains("shaders/k.wgsl:6:"), "the error is on line 6 of the kernel: {e}");
    assert!(!e.contains("common.wgsl"), "{e}");
}

#[test]
fn an_error_in_common_is_blamed_on_common() {
    let broken = COMMON.replace("return x * 2.0;", "return x * true;");
    let kernel = "@compute @workgroup_size(64)\nfn main() {\n    let y = helper(1.0);\n}\n";
    let e = wgsl::check_kernel("shaders/k.wgsl", kernel, "shaders/common.wgsl", &broken).unwrap_err();
    assert!(e.contains("shaders/common.wgsl:6:"), "the function on line 6 of common.wgsl: {e}");
    assert!(e.contains("7 │") && e.contains("return x * true"), "its line 7 shown: {e}");
    assert!(!e.contains("shaders/k.wgsl"), "{e}");
}

#[test]
fn a_clash_between_kernel_and_common_names_the_file_it_is_in() {
    // Valid alone, invalid together: the kernel redefines common's helper.
    let kernel = "fn helper(x: f32) -> f32 {\n    return x;\n}\n@compute @workgroup_size(64)\nfn main() {}\n";
    let e = wgsl::check_kernel("shaders/k.wgsl", kernel, "shaders/common.wgsl", COMMON).unwrap_err();
    assert!(e.contains("redefinition of `helper`") && e.contains("shaders/common.wgsl"), "{e}");
    assert!(e.contains("line L > 6 is line L − 6 of shaders/common.wgsl"), "{e}");
}

#[test]
fn valid_kernels_compose_and_lay_out_their_structs() {
    let kernel = "struct P { a: u32, b: vec4<f32> }\n@group(0) @binding(0) var<uniform> p: P;\n@compute @workgroup_size(64)\nfn main() {\n    let c = p.a;\n}\n";
    let (_, module) = wgsl::check_kernel("shaders/k.wgsl", kernel, "shaders/common.wgsl", COMMON).unwrap();
    let layouts = wgsl::struct_layouts(&module).unwrap();
    let (_, size, members) = layouts.iter().find(|(n, _, _)| n == "P").unwrap();
    assert_eq!(*size, 32);
    assert_eq!((members[1].name.as_str(), members[1].offset, members[1].size), ("b", 16, 16));
}

const REDUCE: &str = "// reduce\nvar<workgroup> r: array<f32, REDUCE_WG>;\n\nfn reduce_sum(lid: u32, v: f32) -> f32 {\n    r[lid] = v;\n    return r[0];\n}\n";

#[test]
fn kernels_that_declare_a_reduction_size_get_the_reductions() {
    let plain = "@compute @workgroup_size(64)\nfn main() {}\n";
    let reducing = "const REDUCE_WG: u32 = 64u;\n@compute @workgroup_size(64)\nfn main(@builtin(local_invocation_index) l: u32) {\n    let s = reduce_sum(l, 1.0);\n}\n";
    let (reduce, common) = (("shaders/reduce.wgsl", REDUCE), ("shaders/common.wgsl", COMMON));
    assert_eq!(wgsl::parts_for(plain, reduce, common), vec![common]);
    let parts = wgsl::parts_for(reducing, reduce, common);
    assert_eq!(parts, vec![reduce, common]);
    wgsl::check_composed("shaders/k.wgsl", reducing, &parts).unwrap();
    // A clash with the reductions names reduce.wgsl and maps its lines back.
    let clash = format!("{reducing}fn reduce_sum(a: u32, b: f32) -> f32 {{\n    return b;\n}}\n");
    let e = wgsl::check_composed("shaders/k.wgsl", &clash, &parts).unwrap_err();
    assert!(e.contains("redefinition of `reduce_sum`") && e.contains("shaders/reduce.wgsl"), "{e}");
    assert!(e.contains("lines 10–16 are line L − 9 of shaders/reduce.wgsl"), "{e}");
    assert!(e.contains("line L > 17 is line L − 17 of shaders/common.wgsl"), "{e}");
    // An error inside the reductions is reported against them, checked on their own.
    let e = wgsl::check_reduce("shaders/reduce.wgsl", &REDUCE.replace("return r[0];", "return true;")).unwrap_err();
    assert!(e.contains("shaders/reduce.wgsl"), "{e}");
}
