// Goal correspondences (SPEC §5): each keypoint descriptor against every cell of the goal
// image's descriptor map, per goal instance. CPU twin: `src/cpu/goal_match.rs`.
//
// One workgroup per (keypoint, group) of this dispatch's keypoints; a group is one goal instance's mask cells (or the whole
// map when the goal has no masks). The threads take the group's cells lid, lid + 64, ...,
// compute the cosine (the host supplies the inverse norms of the keypoint and of every cell),
// and a tree reduction finds the best (ties: the lowest cell). Then the cells of the group in
// a (2r + 1)² window around the best one, one per thread, give a soft-argmax pixel:
// Σ exp((s − s_best) / τ) · pixel / Σ exp((s − s_best) / τ).
//
// The map arrives row-major (cells × C). For a hardware GPU `transpose_map` first lays it out
// channel-major (C × cells, one more pass over a few MB), so that the 64 threads of a
// workgroup, each on its own cell, read 64 consecutive floats at every channel instead of 64
// floats C × 4 bytes apart. A CPU adapter keeps the row-major map: there each "thread" is a SIMD
// lane that streams its own row, and the channel-major walk (a new page per channel) measured
// 2.2× slower on lavapipe.

const WG: u32 = 64u;
// The workgroup reductions (`reduce.wgsl`) over a workgroup of WG threads.
const REDUCE_WG: u32 = WG;
// `plan::goal::NO_GROUP`, `plan::goal::NO_CELL`, `plan::goal::NO_MATCH_COSINE`.
const NO_GROUP: u32 = 0xffffffffu;
const NO_CELL: u32 = 0xffffffffu;
const NO_MATCH_COSINE: f32 = -2.0;

// Host mirror: `gpu::layout::MatchParams`. A map too large for one binding is bound a band of
// rows at a time: rows [row_offset, row_offset + bound_rows) are bound, the cells
// [cell_begin, cell_end) of the band (indices within it) are the ones this dispatch owns, and
// the rows around them are there for the soft-argmax window.
struct MatchParams {
    n_queries: u32,
    n_groups: u32,
    channels: u32,
    map_width: u32,
    // The whole map's height (the pixel scale).
    map_height: u32,
    image_width: u32,
    image_height: u32,
    radius: u32,
    temperature: f32,
    // Workgroups per dispatch row (x) for the keypoint index.
    row_groups: u32,
    row_offset: u32,
    bound_rows: u32,
    cell_begin: u32,
    cell_end: u32,
    // 1: read `map_t` (channel-major), 0: `map` (row-major).
    channel_major: u32,
    _pad1: u32,
}

// Host mirror: `gpu::layout::GpuMatch`.
struct Match {
    cosine: f32,
    cell: u32,
    pixel: vec2<f32>,
}

@group(0) @binding(0) var<uniform> params: MatchParams;
@group(0) @binding(1) var<storage, read> map: array<f32>;
@group(0) @binding(2) var<storage, read> cell_inv: array<f32>;
@group(0) @binding(3) var<storage, read> cell_group: array<u32>;
@group(0) @binding(4) var<storage, read> queries: array<f32>;
@group(0) @binding(5) var<storage, read> query_inv: array<f32>;
@group(0) @binding(6) var<storage, read_write> matches: array<Match>;
// The bound band of the map, channel-major: channel i of cell n at i × cells + n.
@group(0) @binding(7) var<storage, read_write> map_t: array<f32>;


fn cosine(k: u32, cell: u32) -> f32 {
    let c = params.channels;
    var d = 0.0;
    if params.channel_major == 1u {
        let cells = params.bound_rows * params.map_width;
        for (var i = 0u; i < c; i++) {
            d += queries[k * c + i] * map_t[i * cells + cell];
        }
    } else {
        for (var i = 0u; i < c; i++) {
            d += queries[k * c + i] * map[cell * c + i];
        }
    }
    return d * query_inv[k] * cell_inv[cell];
}

// `map` (cells × C) into `map_t` (C × cells): a thread per cell walking its channels, so at
// each channel the threads of a workgroup write 64 consecutive floats (coalesced); the reads
// are C × 4 bytes apart across threads, but each thread's next channels sit in the cache line it
// just read. No workgroup memory, no barrier, few workgroups (lavapipe pays per workgroup and
// runs barriers as host code).
@compute @workgroup_size(64)
fn transpose_map(@builtin(global_invocation_id) gid: vec3<u32>) {
    let c = params.channels;
    let cells = params.bound_rows * params.map_width;
    let n = gid.x;
    if n >= cells {
        return;
    }
    for (var i = 0u; i < c; i++) {
        map_t[i * cells + n] = map[n * c + i];
    }
}

@compute @workgroup_size(64)
fn goal_match(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let k = wid.z * params.row_groups + wid.x;
    let g = wid.y;
    if k >= params.n_queries {
        return;
    }
    var bs = NO_MATCH_COSINE;
    var bc = NO_CELL;
    for (var cell = params.cell_begin + lid; cell < params.cell_end; cell += WG) {
        if cell_group[cell] == g {
            let s = cosine(k, cell);
            if s > bs {
                bs = s;
                bc = cell;
            }
        }
    }
    let top = reduce_argmax(lid, bs, bc);
    let top_s = top.value;
    let top_c = top.index;
    // Soft-argmax over the window; one cell per thread (the host keeps (2r + 1)² ≤ 64).
    var a = vec4<f32>(0.0);
    let side = 2u * params.radius + 1u;
    if top_c != NO_CELL && lid < side * side {
        let bx = i32(top_c % params.map_width);
        let by = i32(top_c / params.map_width);
        let x = bx + i32(lid % side) - i32(params.radius);
        let y = by + i32(lid / side) - i32(params.radius);
        if x >= 0 && y >= 0 && x < i32(params.map_width) && y < i32(params.bound_rows) {
            let n = u32(y) * params.map_width + u32(x);
            if cell_group[n] == g {
                let w = exp((cosine(k, n) - top_s) / params.temperature);
                let pixel = map_pixel(
                    vec2<f32>(f32(x), f32(u32(y) + params.row_offset)),
                    vec2<u32>(params.image_width, params.image_height),
                    vec2<u32>(params.map_width, params.map_height),
                );
                a = vec4<f32>(w * pixel, w, 0.0);
            }
        }
    }
    let sums = reduce_sum4(lid, a);
    if lid == 0u {
        var pixel = vec2<f32>(0.0);
        var cell = NO_CELL;
        if top_c != NO_CELL {
            pixel = sums.xy / sums.z;
            cell = top_c + params.row_offset * params.map_width;
        }
        matches[k * params.n_groups + g] = Match(top_s, cell, pixel);
    }
}
