// Shared helpers for every kernel: the camera model and pixel conventions of SPEC §1–2, and
// the layout of a pair-packed map.
// The build script appends this file to each kernel (declarations may come in any order, so the
// kernel keeps its own line numbers); its contract and CPU side are `src/kernel/common.rs` and
// `src/cpu/common.rs`, its GPU host side `src/gpu/common.rs`.

// One camera. Host mirror: `gpu::layout::GpuCamera` (must match field for field).
struct Camera {
    // Rows of the world → camera rotation R, with the translation t in `.w`.
    row0: vec4<f32>,
    row1: vec4<f32>,
    row2: vec4<f32>,
    // fx, fy, cx, cy.
    intrinsics: vec4<f32>,
    // Image width, image height, offset of this view's depth in the depth buffer, unused.
    size: vec4<u32>,
}

// One view's map in a pair-packed attribute buffer. Host mirror: `gpu::layout::MapMeta`.
struct MapMeta {
    width: u32,
    height: u32,
    // Offset of the map's first pair in the attribute buffer.
    offset: u32,
    _pad0: u32,
}

// A point with camera depth at or below this is not observed (SPEC §1).
const MIN_DEPTH: f32 = 1e-4;

// Camera coordinates of a world point: p = R x + t.
fn to_camera(cam: Camera, x: vec3<f32>) -> vec3<f32> {
    let h = vec4<f32>(x, 1.0);
    return vec3<f32>(dot(cam.row0, h), dot(cam.row1, h), dot(cam.row2, h));
}

// Pixel (u, v) of a camera-space point with z > MIN_DEPTH.
fn to_pixel(cam: Camera, p: vec3<f32>) -> vec2<f32> {
    return vec2<f32>(
        cam.intrinsics.x * p.x / p.z + cam.intrinsics.z,
        cam.intrinsics.y * p.y / p.z + cam.intrinsics.w,
    );
}

// Nearest pixel index of (u, v) in a width × height image, or -1 when outside.
// Rounds half up (floor(u + 0.5)), the same as the CPU twin.
fn nearest_index(uv: vec2<f32>, width: u32, height: u32) -> i32 {
    let c = floor(uv + vec2<f32>(0.5));
    if !(c.x >= 0.0 && c.y >= 0.0 && c.x < f32(width) && c.y < f32(height)) {
        return -1;
    }
    return i32(c.y) * i32(width) + i32(c.x);
}

// Corner-aligned map coordinate of image pixel (u, v) for a map of map_size cells
// belonging to an image of image_size pixels: pixel 0 ↔ cell 0, pixel W−1 ↔ cell W_m−1.
fn map_coord(uv: vec2<f32>, image_size: vec2<u32>, map_size: vec2<u32>) -> vec2<f32> {
    let num = vec2<f32>(map_size) - vec2<f32>(1.0);
    let den = max(vec2<f32>(image_size) - vec2<f32>(1.0), vec2<f32>(1.0));
    return uv * num / den;
}

// Image pixel of map cell `cell`: the inverse of `map_coord`.
fn map_pixel(cell: vec2<f32>, image_size: vec2<u32>, map_size: vec2<u32>) -> vec2<f32> {
    let num = vec2<f32>(image_size) - vec2<f32>(1.0);
    let den = max(vec2<f32>(map_size) - vec2<f32>(1.0), vec2<f32>(1.0));
    return cell * num / den;
}
