// normal_equations.wgsl: J^T W J of the pose normal equations, per tile (src/render/cpu/
// normal_equations.rs states the maths): forward-mode derivatives of every pixel's five outputs
// (r, g, b, depth, opacity) with respect to the twist, accumulated while walking the tile's list
// back to front as the backward does, then H += sum_channels w J J^T per pixel.
//
// Layout: one workgroup per tile, one thread per pixel, the list in 256-entry batches in
// workgroup memory and compacted to the entries whose footprint meets the tile (as
// rasterize_backward.wgsl). Each pixel keeps its 5 x 6 Jacobian in private memory; an entry's
// twist rows (36 floats, from project_backward.wgsl `twist_rows`) are read from global memory by
// the pixels it covers (the same address for the whole workgroup, so one cached load). The 21
// upper-triangle entries of the tile's H are reduced in a fixed order over the pixels, 10 at a
// time through the same workgroup scratch, into one row per tile; `reduce` sums the rows.

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> sorted_slots: array<u32>;
@group(0) @binding(3) var<storage, read> gauss_of_slot: array<u32>;
@group(0) @binding(4) var<storage, read> splats: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> final_t: array<f32>;
@group(0) @binding(6) var<storage, read> n_contrib: array<u32>;
// Weights of the r, g, b, depth, opacity residuals, each a plane.
@group(0) @binding(7) var<storage, read> weights: array<f32>;
@group(0) @binding(8) var<storage, read> twist_rows: array<f32>;
@group(0) @binding(9) var<storage, read_write> ne_partials: array<f32>;

var<workgroup> wg_a: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_b: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_c: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_gauss: array<u32, WORKGROUP_SIZE>;
const RED_STRIDE: u32 = 272u;
var<workgroup> wg_red: array<f32, 2720>;
var<workgroup> wg_seg: array<f32, 160>;
var<workgroup> wg_max: atomic<u32>;
var<workgroup> wg_flag: u32;
var<workgroup> wg_scan: array<u32, 272>;
var<workgroup> wg_scan_seg: array<u32, 16>;
var<workgroup> wg_order: array<u32, WORKGROUP_SIZE>;
var<workgroup> wg_kept: u32;

fn red_slot(q: u32, t: u32) -> u32 {
    return q * RED_STRIDE + t + t / 16u;
}

// As rasterize_backward.wgsl.
fn reduce_quantities(t: u32, count: u32) -> f32 {
    workgroupBarrier();
    if (t < count * 16u) {
        let q = t / 16u;
        let first = red_slot(q, (t % 16u) * 16u);
        var acc = 0.0;
        for (var i = 0u; i < 16u; i++) {
            acc += wg_red[first + i];
        }
        wg_seg[t] = acc;
    }
    workgroupBarrier();
    var total = 0.0;
    if (t < count) {
        for (var s = 0u; s < 16u; s++) {
            total += wg_seg[t * 16u + s];
        }
    }
    return total;
}

// As rasterize_backward.wgsl.
fn compact(t: u32, keep: u32) -> u32 {
    wg_scan[t + t / 16u] = keep;
    workgroupBarrier();
    if (t < 16u) {
        var acc = 0u;
        for (var i = 0u; i < 16u; i++) {
            acc += wg_scan[t * 17u + i];
            wg_scan[t * 17u + i] = acc;
        }
        wg_scan_seg[t] = acc;
    }
    workgroupBarrier();
    if (t == 0u) {
        var acc = 0u;
        for (var s = 0u; s < 16u; s++) {
            let total = wg_scan_seg[s];
            wg_scan_seg[s] = acc;
            acc += total;
        }
        wg_kept = acc;
    }
    workgroupBarrier();
    if (keep != 0u) {
        wg_order[wg_scan[t + t / 16u] + wg_scan_seg[t / 16u] - 1u] = t;
    }
    return workgroupUniformLoad(&wg_kept);
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let tile = linear_workgroup(wid, nwg);
    let tiles_x = frame.size.z;
    if (tile >= tiles_x * frame.size.w) {
        return;
    }
    let width = frame.size.x;
    let height = frame.size.y;
    let npix = width * height;
    let xb = (tile % tiles_x) * TILE_SIDE;
    let yb = (tile / tiles_x) * TILE_SIDE;
    let px = xb + t % TILE_SIDE;
    let py = yb + t / TILE_SIDE;
    let inside = px < width && py < height;
    let pxf = f32(px);
    let pyf = f32(py);
    let box_lo = vec2<f32>(f32(xb), f32(yb));
    let box_hi = vec2<f32>(f32(min(xb + TILE_SIDE, width) - 1u), f32(min(yb + TILE_SIDE, height) - 1u));
    let bg = frame.bg.xyz;

    var w = array<f32, 5>(0.0, 0.0, 0.0, 0.0, 0.0);
    var tf = 1.0;
    var n = 0u;
    if (inside) {
        let i = py * width + px;
        var any_w = false;
        for (var ch = 0u; ch < 5u; ch++) {
            w[ch] = weights[ch * npix + i];
            any_w = any_w || w[ch] != 0.0;
        }
        tf = final_t[i];
        n = select(0u, n_contrib[i], any_w);
    }
    atomicMax(&wg_max, n);
    workgroupBarrier();
    if (t == 0u) {
        wg_flag = atomicLoad(&wg_max);
    }
    let max_n = workgroupUniformLoad(&wg_flag);
    let range = ranges[tile];

    var jac: array<array<f32, 6>, 5>;
    var trans = tf;
    var s_c = vec3<f32>(0.0);
    var s_d = 0.0;
    let batches = (max_n + WORKGROUP_SIZE - 1u) / WORKGROUP_SIZE;
    for (var bi = batches; bi > 0u; bi--) {
        let b0 = (bi - 1u) * WORKGROUP_SIZE;
        let m = min(WORKGROUP_SIZE, max_n - b0);
        workgroupBarrier();
        var keep = 0u;
        if (t < m) {
            let g = gauss_of_slot[sorted_slots[range.x + b0 + t]];
            let a = splats[3u * g];
            let cb = splats[3u * g + 1u];
            let cc = splats[3u * g + 2u];
            wg_a[t] = a;
            wg_b[t] = cb;
            wg_c[t] = cc;
            wg_gauss[t] = g;
            let ext = vec2<f32>(cb.w, cc.w);
            let lo = a.xy - ext;
            let hi = a.xy + ext;
            let misses = ext.x < 0.0 || lo.x > box_hi.x || hi.x < box_lo.x || lo.y > box_hi.y
                || hi.y < box_lo.y;
            keep = select(1u, 0u, misses);
        }
        let kept = compact(t, keep);
        // No barrier inside: each pixel walks the kept entries on its own.
        for (var j = kept; j > 0u; j--) {
            let e = wg_order[j - 1u];
            let k = b0 + e;
            if (k >= n) {
                continue;
            }
            let a = wg_a[e];
            let cb = wg_b[e];
            let dx = a.x - pxf;
            let dy = a.y - pyf;
            let power = -0.5 * (cb.x * dx * dx + cb.z * dy * dy) - cb.y * dx * dy;
            let og = a.w * exp_splat(power);
            let unclamped = og < ALPHA_MAX;
            let alpha = select(ALPHA_MAX, og, unclamped);
            if (power > 0.0 || alpha < ALPHA_MIN) {
                continue;
            }
            let col = wg_c[e].xyz;
            let inv = 1.0 / (1.0 - alpha);
            let tj = trans * inv;
            trans = tj;
            let wt = alpha * tj;
            let d_out = array<f32, 5>(
                col.x * tj - (s_c.x + tf * bg.x) * inv,
                col.y * tj - (s_c.y + tf * bg.y) * inv,
                col.z * tj - (s_c.z + tf * bg.z) * inv,
                a.z * tj - s_d * inv,
                tf * inv,
            );
            s_c += col * wt;
            s_d += a.z * wt;
            let rows = 36u * wg_gauss[e];
            if (unclamped) {
                let coef = array<f32, 5>(
                    -(cb.x * dx + cb.y * dy) * alpha,
                    -(cb.z * dy + cb.y * dx) * alpha,
                    -0.5 * dx * dx * alpha,
                    -(dx * dy) * alpha,
                    -0.5 * dy * dy * alpha,
                );
                for (var jj = 0u; jj < 6u; jj++) {
                    var da = 0.0;
                    for (var q = 0u; q < 5u; q++) {
                        da += coef[q] * twist_rows[rows + 6u * q + jj];
                    }
                    for (var ch = 0u; ch < 5u; ch++) {
                        jac[ch][jj] += d_out[ch] * da;
                    }
                }
            }
            // The depth output's direct dependence on z.
            for (var jj = 0u; jj < 6u; jj++) {
                jac[3][jj] += wt * twist_rows[rows + 30u + jj];
            }
        }
    }
    // Per pixel, the upper triangle of sum_ch w_ch J_ch J_ch^T, then the tile's sums.
    var h = array<f32, 21>();
    for (var ch = 0u; ch < 5u; ch++) {
        if (w[ch] == 0.0) {
            continue;
        }
        var idx = 0u;
        for (var r = 0u; r < 6u; r++) {
            let wa = w[ch] * jac[ch][r];
            for (var c = r; c < 6u; c++) {
                h[idx] += wa * jac[ch][c];
                idx++;
            }
        }
    }
    for (var chunk = 0u; chunk < 3u; chunk++) {
        let first = chunk * 10u;
        let count = min(10u, 21u - first);
        workgroupBarrier();
        for (var q = 0u; q < count; q++) {
            wg_red[red_slot(q, t)] = h[first + q];
        }
        let total = reduce_quantities(t, count);
        if (t < count) {
            ne_partials[21u * tile + first + t] = total;
        }
    }
}
