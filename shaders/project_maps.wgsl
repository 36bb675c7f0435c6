// Linear projection of descriptor maps, C → k (SPEC §2: fusion is linear in the maps, so
// projecting before fusion equals projecting the fused result). CPU twin: `src/cpu/project_maps.rs`.
//
// One thread per (cell, output channel), flattened so that consecutive threads write
// consecutive output channels. Output rows are `out_stride` wide (k rounded up to an even count
// for the pair-wise attribute kernel); the padding channels are written as 0. The matrix is
// stored transposed (C × k), so that at each input channel the threads of a cell read k
// consecutive weights (one coalesced load) and the cell's value (one broadcast), instead of k
// weights C × 4 bytes apart.

// Host mirror: `gpu::layout::ProjectParams`.
struct ProjectParams {
    n_cells: u32,
    in_channels: u32,
    out_channels: u32,
    out_stride: u32,
    row_threads: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: ProjectParams;
@group(0) @binding(1) var<storage, read> cells: array<f32>;
// The k × C projection transposed: row i holds the k weights of input channel i.
@group(0) @binding(2) var<storage, read> matrix_t: array<f32>;
@group(0) @binding(3) var<storage, read_write> projected: array<f32>;

@compute @workgroup_size(64)
fn project(@builtin(global_invocation_id) gid: vec3<u32>) {
    let flat = gid.y * params.row_threads + gid.x;
    let cell = flat / params.out_stride;
    let j = flat - cell * params.out_stride;
    if cell >= params.n_cells {
        return;
    }
    var acc = 0.0;
    if j < params.out_channels {
        let c = params.in_channels;
        let k = params.out_channels;
        for (var i = 0u; i < c; i++) {
            acc += cells[cell * c + i] * matrix_t[i * k + j];
        }
    }
    projected[flat] = acc;
}
