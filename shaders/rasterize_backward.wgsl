// rasterize_backward.wgsl: backward compositing, one workgroup per 16x16 tile and one thread per
// pixel (src/render/cpu/backward.rs states the maths: 3DGS's reverse walk with the running sums
// S_k of what lies behind entry k, T_k recovered as T_{k+1} / (1 - a_k)).
//
// Per tile the list is walked back to front from the largest n_contrib of the tile's pixels, in
// batches of 256 entries loaded into workgroup memory. For each entry every pixel computes its
// 10 screen-space partials (d/du, d/dv, d/dA, d/dB, d/dC, d/dopacity, d/drgb, d/dz) and the
// workgroup sums them in a fixed order (raking, as in common.wgsl: 160 threads each sum 16
// pixels of one quantity, 10 threads sum the 16 segment totals), before anything touches global
// memory. Then:
// - deterministic mode: the 10 sums are stored at the entry's slot. A slot belongs to exactly
//   one (tile, Gaussian) pair, hence to this workgroup alone: no atomics at all, and
//   project_backward sums a Gaussian's slots in slot order, so results repeat bit for bit;
// - fast mode: the sums are added to the Gaussian's 10 accumulators, with atomicAdd on
//   atomic<f32> where the adapter offers it and a compare-and-swap loop otherwise (core WGSL has
//   no f32 atomics): memory per Gaussian instead of per intersection, at the price of an order
//   that depends on scheduling.
// An entry whose footprint box misses the tile's pixel centres contributes nothing anywhere in
// the tile: each batch is compacted to the entries that pass (a workgroup scan, so the loop
// bound is uniform and barriers stay in uniform control flow), which saves two barriers per
// skipped entry (the footprint is conservative, see project.wgsl).
// The background gradient sum_pixels dL/dC T_final is reduced per tile the same way.

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> sorted_slots: array<u32>;
@group(0) @binding(3) var<storage, read> gauss_of_slot: array<u32>;
@group(0) @binding(4) var<storage, read> splats: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> final_t: array<f32>;
@group(0) @binding(6) var<storage, read> n_contrib: array<u32>;
// dL/dcolor r, g, b, dL/ddepth, dL/dopacity planes.
@group(0) @binding(7) var<storage, read> upstream: array<f32>;
@group(0) @binding(8) var<storage, read_write> entry_grads: array<f32>;
// Fast mode's per-Gaussian accumulators (f32 bits). Where the adapter has f32 atomics the host
// swaps this declaration and `atomic_add_f32` for their atomic<f32> forms (markers below).
@group(0) @binding(9) var<storage, read_write> accum: array<atomic<u32>>; // ACCUM_DECL
@group(0) @binding(10) var<storage, read_write> bg_partials: array<f32>;

var<workgroup> wg_a: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_b: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_c: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_slot: array<u32, WORKGROUP_SIZE>;
var<workgroup> wg_gauss: array<u32, WORKGROUP_SIZE>;
// 10 quantities x 256 pixels, one padding word per 16 (stride 17: the raking threads of one
// quantity start on different banks).
const RED_STRIDE: u32 = 272u;
var<workgroup> wg_red: array<f32, 2720>;
var<workgroup> wg_seg: array<f32, 160>;
var<workgroup> wg_max: atomic<u32>;
var<workgroup> wg_flag: u32;

fn red_slot(q: u32, t: u32) -> u32 {
    return q * RED_STRIDE + t + t / 16u;
}

// Fixed-order sum over the workgroup of quantities 0..count (count <= 10) stored in wg_red;
// thread q < count gets quantity q's total. Uniform control flow.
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

// Entries of the batch that pass the footprint test, in list order: thread t's flag `keep`
// goes through a raking exclusive scan (wg_order[rank] = t for kept entries); returns the
// number kept, uniformly. Skipping the others saves their two reduction barriers each.
var<workgroup> wg_scan: array<u32, 272>;
var<workgroup> wg_scan_seg: array<u32, 16>;
var<workgroup> wg_order: array<u32, WORKGROUP_SIZE>;
var<workgroup> wg_kept: u32;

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

// BEGIN_CAS_ADD
fn atomic_add_f32(i: u32, v: f32) {
    var old = atomicLoad(&accum[i]);
    loop {
        let r = atomicCompareExchangeWeak(&accum[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if (r.exchanged) {
            break;
        }
        old = r.old_value;
    }
}
// END_CAS_ADD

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
    // The tile's pixel-centre box, for the uniform footprint skip.
    let box_lo = vec2<f32>(f32(xb), f32(yb));
    let box_hi = vec2<f32>(f32(min(xb + TILE_SIDE, width) - 1u), f32(min(yb + TILE_SIDE, height) - 1u));
    let bg = frame.bg.xyz;

    var gc = vec3<f32>(0.0);
    var gd = 0.0;
    var go = 0.0;
    var tf = 1.0;
    var n = 0u;
    if (inside) {
        let i = py * width + px;
        gc = vec3<f32>(upstream[i], upstream[npix + i], upstream[2u * npix + i]);
        gd = upstream[3u * npix + i];
        go = upstream[4u * npix + i];
        tf = final_t[i];
        let live = any(gc != vec3<f32>(0.0)) || gd != 0.0 || go != 0.0;
        n = select(0u, n_contrib[i], live);
    }
    // Background: sum dL/dC T_final over the tile (outside pixels hold zeros).
    let gbg = gc * tf;
    wg_red[red_slot(0u, t)] = gbg.x;
    wg_red[red_slot(1u, t)] = gbg.y;
    wg_red[red_slot(2u, t)] = gbg.z;
    atomicMax(&wg_max, n);
    let bg_sum = reduce_quantities(t, 3u);
    if (t < 3u) {
        bg_partials[3u * tile + t] = bg_sum;
    }
    workgroupBarrier();
    if (t == 0u) {
        wg_flag = atomicLoad(&wg_max);
    }
    let max_n = workgroupUniformLoad(&wg_flag);
    let range = ranges[tile];
    let deterministic = frame.size2.z != 0u;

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
            let slot = sorted_slots[range.x + b0 + t];
            let g = gauss_of_slot[slot];
            let a = splats[3u * g];
            let cb = splats[3u * g + 1u];
            let cc = splats[3u * g + 2u];
            wg_a[t] = a;
            wg_b[t] = cb;
            wg_c[t] = cc;
            wg_slot[t] = slot;
            wg_gauss[t] = g;
            let ext = vec2<f32>(cb.w, cc.w);
            let lo = a.xy - ext;
            let hi = a.xy + ext;
            let misses = ext.x < 0.0 || lo.x > box_hi.x || hi.x < box_lo.x || lo.y > box_hi.y
                || hi.y < box_lo.y;
            keep = select(1u, 0u, misses);
        }
        let kept = compact(t, keep);
        for (var j = kept; j > 0u; j--) {
            let e = wg_order[j - 1u];
            let a = wg_a[e];
            let cb = wg_b[e];
            let cc = wg_c[e];
            let k = b0 + e;
            var g = array<f32, 10>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
            if (k < n) {
                let dx = a.x - pxf;
                let dy = a.y - pyf;
                let power = -0.5 * (cb.x * dx * dx + cb.z * dy * dy) - cb.y * dx * dy;
                let gauss = exp_splat(power);
                let og = a.w * gauss;
                let unclamped = og < ALPHA_MAX;
                let alpha = select(ALPHA_MAX, og, unclamped);
                if (!(power > 0.0) && !(alpha < ALPHA_MIN)) {
                    let inv = 1.0 / (1.0 - alpha);
                    let tj = trans * inv;
                    trans = tj;
                    let w = alpha * tj;
                    let col = cc.xyz;
                    let d_alpha = gc.x * (col.x * tj - (s_c.x + tf * bg.x) * inv)
                        + gc.y * (col.y * tj - (s_c.y + tf * bg.y) * inv)
                        + gc.z * (col.z * tj - (s_c.z + tf * bg.z) * inv)
                        + gd * (a.z * tj - s_d * inv)
                        + go * tf * inv;
                    s_c += col * w;
                    s_d += a.z * w;
                    g[6] = gc.x * w;
                    g[7] = gc.y * w;
                    g[8] = gc.z * w;
                    g[9] = gd * w;
                    let dl = select(0.0, d_alpha, unclamped);
                    g[5] = dl * gauss;
                    let dp = dl * alpha;
                    g[0] = -(dp * (cb.x * dx + cb.y * dy));
                    g[1] = -(dp * (cb.z * dy + cb.y * dx));
                    g[2] = -(dp * 0.5 * dx * dx);
                    g[3] = -(dp * dx * dy);
                    g[4] = -(dp * 0.5 * dy * dy);
                }
            }
            for (var q = 0u; q < SPLAT_GRAD_LEN; q++) {
                wg_red[red_slot(q, t)] = g[q];
            }
            let total = reduce_quantities(t, SPLAT_GRAD_LEN);
            if (t < SPLAT_GRAD_LEN) {
                if (deterministic) {
                    entry_grads[SPLAT_GRAD_LEN * wg_slot[e] + t] = total;
                } else if (total != 0.0) {
                    atomic_add_f32(SPLAT_GRAD_LEN * wg_gauss[e] + t, total);
                }
            }
        }
    }
}
