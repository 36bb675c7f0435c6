// Farthest point sampling (SPEC §4), in one workgroup and one dispatch. CPU twin: `src/cpu/fps.rs`.
//
// The workgroup keeps, per candidate, its squared distance to the nearest pick so far; each
// round folds in the last pick and reduces to the candidate farthest from all picks (ties: the
// lowest index), which becomes the next pick. No host round trip between picks.

// Host mirror: `gpu::layout::FpsParams`.
struct FpsParams {
    n: u32,
    k: u32,
    start: u32,
    _pad0: u32,
}

const WG: u32 = 256u;

@group(0) @binding(0) var<uniform> fparams: FpsParams;
@group(0) @binding(1) var<storage, read> candidates: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> nearest: array<f32>;
@group(0) @binding(3) var<storage, read_write> picks: array<u32>;

var<workgroup> best_d: array<f32, WG>;
var<workgroup> best_i: array<u32, WG>;
var<workgroup> last_pick: u32;

@compute @workgroup_size(256)
fn fps(@builtin(local_invocation_index) t: u32) {
    for (var i = t; i < fparams.n; i += WG) {
        nearest[i] = 3.4e38;
    }
    if t == 0u {
        picks[0] = fparams.start;
        last_pick = fparams.start;
    }
    workgroupBarrier();
    for (var j = 1u; j < fparams.k; j++) {
        let p = candidates[last_pick].xyz;
        var bd = -1.0;
        var bi = 0u;
        for (var i = t; i < fparams.n; i += WG) {
            let d = candidates[i].xyz - p;
            let m = min(nearest[i], dot(d, d));
            nearest[i] = m;
            if m > bd {
                bd = m;
                bi = i;
            }
        }
        best_d[t] = bd;
        best_i[t] = bi;
        workgroupBarrier();
        for (var s = WG / 2u; s > 0u; s >>= 1u) {
            if t < s {
                let od = best_d[t + s];
                let oi = best_i[t + s];
                if od > best_d[t] || (od == best_d[t] && oi < best_i[t]) {
                    best_d[t] = od;
                    best_i[t] = oi;
                }
            }
            workgroupBarrier();
        }
        if t == 0u {
            picks[j] = best_i[0];
            last_pick = best_i[0];
        }
        workgroupBarrier();
    }
}
