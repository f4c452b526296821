// project_backward.wgsl: per Gaussian, the sum of its per-tile screen-space gradients and the
// chain rule to its parameters and to the camera twist (src/render/cpu/projection.rs
// `project_backward`, whose comments give the maths; the chain is recomputed from the resident
// parameters with the forward's own `make_chain`).
//
// One thread per Gaussian. Deterministic mode sums the Gaussian's slots in slot order (its tiles
// row-major), which is the CPU's order too; fast mode reads the 10 accumulators the backward
// raster added into. Output per Gaussian: 16 floats (dL/dmean 3, dL/dq 4, dL/dlog-scale 3,
// dL/dopacity-logit 1, dL/drgb 3, the NDC 2D-mean norm 1, padding 1) and its 6 twist partials,
// which `reduce` sums in a fixed order, so only 6 floats cross the bus for pose-only requests.
// `twist_rows` evaluates the same chain on unit gradients for the normal equations.

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> params: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> splats: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> counts: array<u32>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;
@group(0) @binding(5) var<storage, read> entry_grads: array<f32>;
@group(0) @binding(6) var<storage, read> accum: array<f32>;
@group(0) @binding(7) var<storage, read_write> grads: array<f32>;
@group(0) @binding(8) var<storage, read_write> pose_partials: array<f32>;

@group(0) @binding(9) var<storage, read_write> twist_rows_out: array<f32>;

struct Backprop {
    pose: array<f32, 6>,
    params: array<f32, 16>,
}

// The chain rule for Gaussian i (visible) from its screen-space gradient g; `with_params`
// false skips the parameter gradients (the twist rows of the normal equations need only the
// twist).
fn backprop(i: u32, g: array<f32, 10>, with_params: bool) -> Backprop {
    var out: Backprop;
    let p0 = params[4u * i];
    let q_raw = params[4u * i + 1u];
    let ls = params[4u * i + 2u].xyz;
    let rgb = params[4u * i + 3u].xyz;
    let p_c = cam_from_world(frame, p0.xyz);
    let n2 = dot(q_raw, q_raw);
    let inv_norm = 1.0 / sqrt(n2);
    let qn = q_raw * inv_norm;
    let scale = exp(ls);
    let ch = make_chain(frame, p_c, qn, scale);
    let conic = splats[3u * i + 1u].xyz;
    let opacity = splats[3u * i].w;
    let x = p_c.x;
    let y = p_c.y;
    let inv_z = ch.inv_z;
    let inv_z2 = inv_z * inv_z;

    // Conic -> covariance: dL/dSigma = -Q G_Q Q (symmetric part).
    let qa = conic.x;
    let qb = conic.y;
    let qc = conic.z;
    let ga = g[2];
    let gb = 0.5 * g[3];
    let gcc = g[4];
    let p00 = ga * qa + gb * qb;
    let p01 = ga * qb + gb * qc;
    let p10 = gb * qa + gcc * qb;
    let p11 = gb * qb + gcc * qc;
    let s00 = -(qa * p00 + qb * p10);
    let s11 = -(qb * p01 + qc * p11);
    let s01 = -0.5 * ((qa * p01 + qb * p11) + (qb * p00 + qc * p10));
    // dL/dN = 2 S N.
    let gn0 = 2.0 * (s00 * ch.n0 + s01 * ch.n1);
    let gn1 = 2.0 * (s01 * ch.n0 + s11 * ch.n1);
    // dL/dT = G_N M^T.
    let m = ch.m;
    let gt0 = vec3<f32>(dot(gn0, m[0]), dot(gn0, m[1]), dot(gn0, m[2]));
    let gt1 = vec3<f32>(dot(gn1, m[0]), dot(gn1, m[1]), dot(gn1, m[2]));
    // dL/dJ (structural entries) = G_T W^T, dL/dW = J^T G_T.
    let w0 = frame.r0.xyz;
    let w1 = frame.r1.xyz;
    let w2 = frame.r2.xyz;
    let gj00 = dot(gt0, w0);
    let gj02 = dot(gt0, w2);
    let gj11 = dot(gt1, w1);
    let gj12 = dot(gt1, w2);
    let gw0 = ch.j00 * gt0;
    let gw1 = ch.j11 * gt1;
    let gw2 = ch.j02 * gt0 + ch.j12 * gt1;

    let gu = g[0];
    let gv = g[1];
    let dx_on = select(1.0, 0.0, (ch.flags & 1u) != 0u);
    let dy_on = select(1.0, 0.0, (ch.flags & 2u) != 0u);
    let fx = frame.intr.x;
    let fy = frame.intr.y;
    let dj02_dx = -fx * dx_on * inv_z2;
    let dj12_dy = -fy * dy_on * inv_z2;
    let dj02_dz = fx * (dx_on * x * inv_z + ch.tan.x) * inv_z2;
    let dj12_dz = fy * (dy_on * y * inv_z + ch.tan.y) * inv_z2;
    let gpx = gu * fx * inv_z + gj02 * dj02_dx;
    let gpy = gv * fy * inv_z + gj12 * dj12_dy;
    let gpz = -(gu * fx * x + gv * fy * y) * inv_z2 - gj00 * fx * inv_z2 - gj11 * fy * inv_z2
        + gj02 * dj02_dz + gj12 * dj12_dz + g[9];
    let gp = vec3<f32>(gpx, gpy, gpz);

    // Twist: theta . (A21 - A12, A02 - A20, A10 - A01) with A = G_W W^T.
    let a01 = dot(gw0, w1);
    let a02 = dot(gw0, w2);
    let a10 = dot(gw1, w0);
    let a12 = dot(gw1, w2);
    let a20 = dot(gw2, w0);
    let a21 = dot(gw2, w1);
    out.pose = array<f32, 6>(
        gp.x,
        gp.y,
        gp.z,
        p_c.y * gp.z - p_c.z * gp.y + (a21 - a12),
        p_c.z * gp.x - p_c.x * gp.z + (a02 - a20),
        p_c.x * gp.y - p_c.y * gp.x + (a10 - a01),
    );
    if (!with_params) {
        return out;
    }

    // dL/dp_w = W^T dL/dp_c.
    let gmean = w0 * gp.x + w1 * gp.y + w2 * gp.z;
    // dL/dM = T^T G_N; dL/dR_kj = G_M_kj s_j, dL/dlog s_j = sum_k G_M_kj R_kj s_j.
    let t0 = ch.t0;
    let t1 = ch.t1;
    let gm0 = t0.x * gn0 + t1.x * gn1;
    let gm1 = t0.y * gn0 + t1.y * gn1;
    let gm2 = t0.z * gn0 + t1.z * gn1;
    let r = ch.r;
    let gr0 = gm0 * scale;
    let gr1 = gm1 * scale;
    let gr2 = gm2 * scale;
    let gls = (gm0 * r[0] + gm1 * r[1] + gm2 * r[2]) * scale;
    let qw = qn.x;
    let qx = qn.y;
    let qy = qn.z;
    let qz = qn.w;
    let dw = 2.0 * (-qz * gr0.y + qy * gr0.z + qz * gr1.x - qx * gr1.z - qy * gr2.x + qx * gr2.y);
    let dqx = 2.0 * (qy * gr0.y + qz * gr0.z + qy * gr1.x - 2.0 * qx * gr1.y - qw * gr1.z
        + qz * gr2.x + qw * gr2.y - 2.0 * qx * gr2.z);
    let dqy = 2.0 * (-2.0 * qy * gr0.x + qx * gr0.y + qw * gr0.z + qx * gr1.x + qz * gr1.z
        - qw * gr2.x + qz * gr2.y - 2.0 * qy * gr2.z);
    let dqz = 2.0 * (-2.0 * qz * gr0.x - qw * gr0.y + qx * gr0.z + qw * gr1.x - 2.0 * qz * gr1.y
        + qy * gr1.z + qx * gr2.x + qy * gr2.y);
    let dq = vec4<f32>(dw, dqx, dqy, dqz);
    let proj = dot(qn, dq);
    let grot = (dq - qn * proj) * inv_norm;
    let gopa = g[5] * opacity * (1.0 - opacity);
    let gcol = select(vec3<f32>(g[6], g[7], g[8]), vec3<f32>(0.0), rgb < vec3<f32>(0.0));
    let nx = gu * f32(frame.size.x) * 0.5;
    let ny = gv * f32(frame.size.y) * 0.5;
    out.params = array<f32, 16>(
        gmean.x, gmean.y, gmean.z,
        grot.x, grot.y, grot.z, grot.w,
        gls.x, gls.y, gls.z,
        gopa,
        gcol.x, gcol.y, gcol.z,
        sqrt(nx * nx + ny * ny),
        0.0,
    );
    return out;
}

fn write_zero(i: u32) {
    for (var k = 0u; k < 16u; k++) {
        grads[16u * i + k] = 0.0;
    }
    for (var k = 0u; k < 6u; k++) {
        pose_partials[6u * i + k] = 0.0;
    }
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = linear_workgroup(wid, nwg) * WORKGROUP_SIZE + t;
    if (i >= frame.size2.x) {
        return;
    }
    let count = counts[i];
    if (count == 0u) {
        write_zero(i);
        return;
    }
    var g = array<f32, 10>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    if (frame.size2.z != 0u) {
        let first = offsets[i];
        for (var s = 0u; s < count; s++) {
            for (var q = 0u; q < SPLAT_GRAD_LEN; q++) {
                g[q] += entry_grads[SPLAT_GRAD_LEN * (first + s) + q];
            }
        }
    } else {
        for (var q = 0u; q < SPLAT_GRAD_LEN; q++) {
            g[q] = accum[SPLAT_GRAD_LEN * i + q];
        }
    }

    let with_params = frame.mode.x != 0u;
    let r = backprop(i, g, with_params);
    for (var k = 0u; k < 6u; k++) {
        pose_partials[6u * i + k] = r.pose[k];
    }
    if (with_params) {
        for (var k = 0u; k < 16u; k++) {
            grads[16u * i + k] = r.params[k];
        }
    }
}

// The twist rows d(u, v, A, B, C, z) / d tau of Gaussian i for the normal equations: the
// chain rule applied to unit screen-space gradients (cpu/normal_equations.rs `pose_rows`).
@compute @workgroup_size(WORKGROUP_SIZE)
fn twist_rows(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = linear_workgroup(wid, nwg) * WORKGROUP_SIZE + t;
    if (i >= frame.size2.x) {
        return;
    }
    let visible = counts[i] != 0u;
    let picks = array<u32, 6>(0u, 1u, 2u, 3u, 4u, 9u);
    for (var row = 0u; row < 6u; row++) {
        var unit = array<f32, 10>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        unit[picks[row]] = 1.0;
        var pose = array<f32, 6>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        if (visible) {
            pose = backprop(i, unit, false).pose;
        }
        for (var j = 0u; j < 6u; j++) {
            twist_rows_out[36u * i + 6u * row + j] = pose[j];
        }
    }
}
