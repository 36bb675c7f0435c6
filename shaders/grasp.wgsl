// Scoring parallel-jaw grasp candidates against a frame's fused distance. Contract:
// `src/kernel/grasp.rs`; CPU twin: `src/cpu/grasp.rs`.
//
// One workgroup of 64 threads per candidate. Each thread fuses the distance at two of the 128
// template points (thread t: points t and t + 64, moved by the candidate's pose), so consecutive
// threads read nearby depth pixels of each view. The closing line's 32 distances go to
// workgroup memory; the finger and palm samples are reduced to their minimum (the clearance).
// Thread 0 then walks the line in from both fingers for the contacts (the contract's
// `contacts`), 12 threads fuse the contacts' central-difference taps, and thread 0 writes the
// score. One dispatch for the whole batch, one readback of 32 bytes per candidate.

// Host mirror: `gpu::layout::GraspParams`.
struct GraspParams {
    n_candidates: u32,
    n_views: u32,
    row_groups: u32,
    _pad0: u32,
    mu: f32,
    eps: f32,
    far: f32,
    // Half the opening: the line's ends.
    half_opening: f32,
    normal_step: f32,
    // A sample a view sees at least this far in front of its surface is free space.
    seen_free: f32,
    // Where along the approach the closing line is (its points come in the template).
    line_depth: f32,
    _pad3: u32,
}

// A candidate's pose. Host mirror: `gpu::layout::GpuGraspPose`.
struct GraspPose {
    centre: vec4<f32>,
    closing: vec4<f32>,
    approach: vec4<f32>,
}

// A candidate's score. Host mirror: `gpu::layout::GpuGraspScore`.
struct GraspScore {
    // 0 contact, 1 blocked, 2 empty (`GraspCode`).
    code: u32,
    contact_a: f32,
    contact_b: f32,
    cos_a: f32,
    cos_b: f32,
    clearance: f32,
    // The contact normals' mean component along the gripper's y and its approach.
    normal_side: f32,
    normal_approach: f32,
}

const WG: u32 = 64u;
const REDUCE_WG: u32 = WG;
const LINE: u32 = 32u;
const TEMPLATE: u32 = 128u;
const NORMAL_TAPS: u32 = 12u;

@group(0) @binding(0) var<uniform> gparams: GraspParams;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read> depth: array<f32>;
// The gripper-frame template points (xyz).
@group(0) @binding(3) var<storage, read> template_points: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> poses: array<GraspPose>;
@group(0) @binding(5) var<storage, read_write> scores: array<GraspScore>;

var<workgroup> line_d: array<f32, LINE>;
var<workgroup> line_valid: array<u32, LINE>;
var<workgroup> line_free: array<u32, LINE>;
var<workgroup> tap_d: array<f32, NORMAL_TAPS>;
var<workgroup> tap_valid: array<u32, NORMAL_TAPS>;
// The contacts (x_a, x_b) and the code, from thread 0.
var<workgroup> contact: vec2<f32>;
var<workgroup> code: u32;

// The fused distance at x, whether any view sees it (the CPU twin's `fuse::geometry`) and
// whether one sees it free (the twin's `seen_free`).
fn fused(x: vec3<f32>) -> vec3<f32> {
    let mu = gparams.mu;
    var sum_v = 0.0;
    var sum_vd = 0.0;
    var free = 0.0;
    for (var i = 0u; i < gparams.n_views; i++) {
        let cam = cameras[i];
        let p = to_camera(cam, x);
        if p.z <= MIN_DEPTH {
            continue;
        }
        let uv = to_pixel(cam, p);
        let idx = nearest_index(uv, cam.size.x, cam.size.y);
        var d = 0.0;
        if idx >= 0 {
            d = depth[cam.size.z + u32(idx)];
        }
        let r = d - p.z;
        if d > 0.0 && r > -mu {
            sum_v += 1.0;
            sum_vd += clamp(r, -mu, mu);
            if r >= gparams.seen_free {
                free = 1.0;
            }
        }
    }
    if sum_v == 0.0 {
        return vec3<f32>(gparams.far, 0.0, 0.0);
    }
    return vec3<f32>(sum_vd / (sum_v + gparams.eps), 1.0, free);
}

fn apply(pose: GraspPose, q: vec3<f32>) -> vec3<f32> {
    let c = pose.closing.xyz;
    let a = pose.approach.xyz;
    let side = cross(a, c);
    return pose.centre.xyz + c * q.x + side * q.y + a * q.z;
}

fn line_offset(i: u32) -> f32 {
    let h = gparams.half_opening;
    return -h + 2.0 * h * f32(i) / f32(LINE - 1u);
}

fn inside(i: u32) -> bool {
    return line_valid[i] != 0u && line_d[i] <= 0.0 && line_free[i] == 0u;
}

// The contract's `crossing`: sample `free` outside, `hit` inside.
fn crossing(free: u32, hit: u32) -> f32 {
    let x0 = line_offset(free);
    let x1 = line_offset(hit);
    var d0 = 0.0;
    if line_valid[free] != 0u && line_d[free] > 0.0 {
        d0 = line_d[free];
    }
    var s = 1.0;
    if d0 - line_d[hit] > 0.0 {
        s = d0 / (d0 - line_d[hit]);
    }
    return x0 + (x1 - x0) * s;
}

// Thread 0: the contacts and the code (the contract's `contacts`).
fn find_contacts() {
    code = 0u;
    contact = vec2<f32>(0.0);
    if inside(0u) || inside(LINE - 1u) {
        code = 1u;
        return;
    }
    var a = -1;
    for (var i = 1u; i < LINE; i++) {
        if inside(i) {
            a = i32(i);
            break;
        }
    }
    if a < 0 {
        code = 2u;
        return;
    }
    var b = 0u;
    for (var i = LINE - 1u; i > 0u; i--) {
        if inside(i - 1u) {
            b = i - 1u;
            break;
        }
    }
    contact = vec2<f32>(crossing(u32(a) - 1u, u32(a)), crossing(b + 1u, b));
}

// The contract's `normal_taps` point `k`.
fn tap_point(pose: GraspPose, k: u32) -> vec3<f32> {
    let j = k / 6u;
    let axis = (k % 6u) / 2u;
    var e = vec3<f32>(0.0);
    e[axis] = gparams.normal_step;
    if k % 2u == 1u {
        e = -e;
    }
    return pose.centre.xyz + pose.closing.xyz * contact[j] + pose.approach.xyz * gparams.line_depth + e;
}

@compute @workgroup_size(64)
fn score_grasps(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let n = wid.y * gparams.row_groups + wid.x;
    if n >= gparams.n_candidates {
        return;
    }
    let pose = poses[n];
    var low = gparams.far;
    for (var k = lid; k < TEMPLATE; k += WG) {
        let f = fused(apply(pose, template_points[k].xyz));
        if k < LINE {
            line_d[k] = f.x;
            line_valid[k] = u32(f.y);
            line_free[k] = u32(f.z);
        } else if f.y > 0.0 {
            low = min(low, f.x);
        }
    }
    let clearance = -reduce_max(lid, -low);
    if lid == 0u {
        find_contacts();
    }
    workgroupBarrier();
    let found = workgroupUniformLoad(&code) == 0u;
    if found && lid < NORMAL_TAPS {
        let f = fused(tap_point(pose, lid));
        tap_d[lid] = f.x;
        tap_valid[lid] = u32(f.y);
    }
    workgroupBarrier();
    if lid != 0u {
        return;
    }
    var s: GraspScore;
    s.code = code;
    s.clearance = clearance;
    s.contact_a = 0.0;
    s.contact_b = 0.0;
    s.cos_a = 0.0;
    s.cos_b = 0.0;
    s.normal_side = 0.0;
    s.normal_approach = 0.0;
    if found {
        s.contact_a = contact.x;
        s.contact_b = contact.y;
        var cosines = vec2<f32>(0.0);
        var offset = vec2<f32>(0.0);
        var known = 0.0;
        let side = cross(pose.approach.xyz, pose.closing.xyz);
        for (var j = 0u; j < 2u; j++) {
            let o = 6u * j;
            var all = true;
            for (var k = 0u; k < 6u; k++) {
                all = all && tap_valid[o + k] != 0u;
            }
            if all {
                let g = vec3<f32>(tap_d[o] - tap_d[o + 1u], tap_d[o + 2u] - tap_d[o + 3u], tap_d[o + 4u] - tap_d[o + 5u]);
                let len = length(g);
                if len > 0.0 {
                    var push = pose.closing.xyz;
                    if j == 0u {
                        push = -push;
                    }
                    cosines[j] = dot(g, push) / len;
                    offset += vec2<f32>(dot(g, side), dot(g, pose.approach.xyz)) / len;
                    known += 1.0;
                }
            }
        }
        s.cos_a = cosines.x;
        s.cos_b = cosines.y;
        if known > 0.0 {
            s.normal_side = offset.x / known;
            s.normal_approach = offset.y / known;
        }
    }
    scores[n] = s;
}
