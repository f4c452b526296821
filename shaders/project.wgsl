// project.wgsl: per Gaussian, the forward projection (src/render/cpu/projection.rs `project`):
// validity and near-plane culling, camera-space mean, 2D covariance N N^T + 0.3 I, conic, 3DGS
// radius and tile rectangle, opacity, clamped colour and the footprint half-extents; the tile
// count of the Gaussian is what the prefix sum turns into its first key slot.
//
// One thread per Gaussian, no workgroup memory: the work is a few hundred flops per thread and
// the reads are four 16-byte loads, so this stage is bound by memory bandwidth on any GPU.
// Counters (visible, invalid) are integer atomics: order-free, hence deterministic.
// `finalize` runs after the scan and writes the number of intersections into stats[2], which
// the host reads back to size the key buffers (the only read-back of a forward before its
// outputs).

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> params: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> splats: array<vec4<f32>>;
// Tile rectangle [x0, x1) x [y0, y1) as (x0 | x1 << 16, y0 | y1 << 16).
@group(0) @binding(3) var<storage, read_write> rects: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read_write> counts: array<u32>;
@group(0) @binding(5) var<storage, read_write> radii: array<u32>;
// visible, invalid, intersections, unused.
@group(0) @binding(6) var<storage, read_write> stats: array<atomic<u32>>;
@group(0) @binding(7) var<storage, read> offsets: array<u32>;

// Culled (outside or invalid): no tiles, radius 0.
fn cull(i: u32) {
    rects[i] = vec2<u32>(0u, 0u);
    counts[i] = 0u;
    radii[i] = 0u;
}

fn clamp_tiles(v: f32, max_tiles: u32) -> u32 {
    return u32(min(max(floor(v), 0.0), f32(max_tiles)));
}

// The tiles [t.x, t.y) of the 3-sigma range along one axis that hold an integer pixel of
// [m - ext, m + ext] inside the image of `pixels` pixels (cpu/binning.rs `footprint_tiles`):
// a Gaussian composites nowhere else, so it is binned nowhere else. Empty: (0, 0).
fn footprint_axis(t: vec2<u32>, m: f32, ext: f32, pixels: u32) -> vec2<u32> {
    let lo = m - ext;
    let hi = m + ext;
    let n = f32(pixels);
    if (!(lo < n) || !(hi >= 0.0) || hi < lo) {
        return vec2<u32>(0u, 0u);
    }
    let p0 = u32(max(ceil(lo), 0.0));
    let p1 = u32(min(floor(hi), n - 1.0));
    if (p0 > p1) {
        return vec2<u32>(0u, 0u);
    }
    let a = max(t.x, p0 / TILE_SIDE);
    let b = min(t.y, p1 / TILE_SIDE + 1u);
    if (a >= b) {
        return vec2<u32>(0u, 0u);
    }
    return vec2<u32>(a, b);
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn project(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = linear_workgroup(wid, nwg) * WORKGROUP_SIZE + t;
    if (i >= frame.size2.x) {
        return;
    }
    let p0 = params[4u * i];
    let q = params[4u * i + 1u];
    let ls = params[4u * i + 2u].xyz;
    let rgb = params[4u * i + 3u].xyz;
    let ok = finite3(p0.xyz) && finite(p0.w) && finite3(q.xyz) && finite(q.w) && finite3(ls)
        && finite3(rgb);
    if (!ok) {
        cull(i);
        atomicAdd(&stats[1], 1u);
        return;
    }
    let p_c = cam_from_world(frame, p0.xyz);
    if (!finite3(p_c)) {
        cull(i);
        atomicAdd(&stats[1], 1u);
        return;
    }
    if (!(p_c.z > frame.bg.w)) {
        cull(i);
        return;
    }
    let n2 = q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w;
    if (!(n2 > MIN_QUATERNION_NORM2) || !finite(n2)) {
        cull(i);
        atomicAdd(&stats[1], 1u);
        return;
    }
    let inv_norm = 1.0 / sqrt(n2);
    let qn = q * inv_norm;
    let scale = exp(ls);
    let ch = make_chain(frame, p_c, qn, scale);

    let n0 = ch.n0;
    let n1 = ch.n1;
    let a0 = n0.x * n0.x + n0.y * n0.y + n0.z * n0.z;
    let b = n0.x * n1.x + n0.y * n1.y + n0.z * n1.z;
    let c0 = n1.x * n1.x + n1.y * n1.y + n1.z * n1.z;
    let m01 = n0.x * n1.y - n0.y * n1.x;
    let m02 = n0.x * n1.z - n0.z * n1.x;
    let m12 = n0.y * n1.z - n0.z * n1.y;
    let a = a0 + COV2D_DILATION;
    let c = c0 + COV2D_DILATION;
    let det = (m01 * m01 + m02 * m02 + m12 * m12) + COV2D_DILATION * (a0 + c0)
        + COV2D_DILATION * COV2D_DILATION;
    if (!(finite(a) && finite(b) && finite(c) && finite(det) && det > 0.0)) {
        cull(i);
        atomicAdd(&stats[1], 1u);
        return;
    }
    let inv_det = 1.0 / det;
    let conic = vec3<f32>(c * inv_det, -b * inv_det, a * inv_det);
    if (!finite3(conic)) {
        cull(i);
        atomicAdd(&stats[1], 1u);
        return;
    }
    let mid = 0.5 * (a + c);
    let hd = 0.5 * (a - c);
    let disc_raw = hd * hd + b * b;
    let disc = max(disc_raw, 0.1);
    let lambda = mid + sqrt(disc);
    let radius = ceil(3.0 * sqrt(lambda));

    let u = frame.intr.x * p_c.x * ch.inv_z + frame.intr.z;
    let v = frame.intr.y * p_c.y * ch.inv_z + frame.intr.w;
    let tile = f32(TILE_SIDE);
    let tile_m1 = f32(TILE_SIDE - 1u);
    let x0 = clamp_tiles((u - radius) / tile, frame.size.z);
    let x1 = clamp_tiles((u + radius + tile_m1) / tile, frame.size.z);
    let y0 = clamp_tiles((v - radius) / tile, frame.size.w);
    let y1 = clamp_tiles((v + radius + tile_m1) / tile, frame.size.w);
    if (x0 >= x1 || y0 >= y1) {
        cull(i);
        return;
    }

    let opacity = 1.0 / (1.0 + exp(-p0.w));
    // Footprint (cpu/composite.rs `footprint`): the half-extents of the ellipse outside which
    // alpha < 1/255, from Sigma_xx = a and Sigma_yy = c, widened for the f32 rounding of the
    // exponent (which grows with the condition number kappa); the binning below and the backward's
    // uniform skip of a tile's entry rely on it, so it must never be too small: its margins are 4x
    // the CPU's.
    var ext = vec2<f32>(-1.0, -1.0);
    let skip_below = log(ALPHA_MIN) - log(opacity) - 1e-3;
    if (skip_below < 0.0) {
        let lmax = mid + sqrt(disc_raw);
        let kappa = lmax * lmax / det;
        let slack = 64.0 * 1.1920929e-7 * kappa;
        if (slack < 0.25 && finite(kappa)) {
            let grow = 1.0 + 4e-3 + slack;
            let r2 = -2.0 * skip_below;
            ext = vec2<f32>(sqrt(r2 * a) * grow + 4e-3, sqrt(r2 * c) * grow + 4e-3);
        } else {
            ext = vec2<f32>(UNBOUNDED, UNBOUNDED);
        }
    }
    splats[3u * i] = vec4<f32>(u, v, p_c.z, opacity);
    splats[3u * i + 1u] = vec4<f32>(conic, ext.x);
    splats[3u * i + 2u] = vec4<f32>(max(rgb, vec3<f32>(0.0)), ext.y);
    // Binned to the tiles of the rectangle where the footprint box holds a pixel; visibility and
    // the radius stay the 3-sigma rectangle's. No tile: visible, composited nowhere.
    let bx = footprint_axis(vec2<u32>(x0, x1), u, ext.x, frame.size.x);
    let by = footprint_axis(vec2<u32>(y0, y1), v, ext.y, frame.size.y);
    if (bx.x < bx.y && by.x < by.y) {
        rects[i] = vec2<u32>(bx.x | (bx.y << 16u), by.x | (by.y << 16u));
        counts[i] = (bx.y - bx.x) * (by.y - by.x);
    } else {
        rects[i] = vec2<u32>(0u, 0u);
        counts[i] = 0u;
    }
    radii[i] = u32(min(radius, 4294967040.0));
    atomicAdd(&stats[0], 1u);
}

@compute @workgroup_size(1)
fn finalize() {
    let n = frame.size2.x;
    var total = 0u;
    if (n > 0u) {
        total = offsets[n - 1u] + counts[n - 1u];
    }
    atomicStore(&stats[2], total);
}
