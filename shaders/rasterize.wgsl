// rasterize.wgsl: forward compositing, one workgroup per 16x16 tile and one thread per pixel
// (src/render/cpu/forward.rs and composite.rs state the rule this follows step for step).
//
// Per pixel, front to back over the tile's sorted list: power = -(A dx^2 + C dy^2)/2 - B dx dy,
// skipped if power > 0; alpha = min(0.99, o exp(power)), skipped below 1/255; compositing stops
// *before* the entry that would take T below 1e-4; a touch is counted where T (1 - alpha) > 0.5;
// n_contrib = list position of the last composited entry + 1 (the backward starts there).
//
// Layout: the list is consumed in batches of 256 entries that the workgroup loads cooperatively
// into workgroup memory (one entry per thread, a coalesced gather), so each splat is read from
// global memory once per tile rather than once per pixel. Before each batch the workgroup checks
// (one uniform load) whether every pixel has stopped, the only early exit that keeps barriers
// in uniform control flow. Touch counts are reduced per tile in workgroup memory first, so the
// global integer atomic runs once per (tile, Gaussian) rather than once per pixel.

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> sorted_slots: array<u32>;
@group(0) @binding(3) var<storage, read> gauss_of_slot: array<u32>;
@group(0) @binding(4) var<storage, read> splats: array<vec4<f32>>;
// Colour r, g, b, depth, opacity planes, each width * height.
@group(0) @binding(5) var<storage, read_write> planes: array<f32>;
@group(0) @binding(6) var<storage, read_write> final_t: array<f32>;
@group(0) @binding(7) var<storage, read_write> n_contrib: array<u32>;
@group(0) @binding(8) var<storage, read_write> touched: array<atomic<u32>>;

var<workgroup> wg_a: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_b: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_c: array<vec4<f32>, WORKGROUP_SIZE>;
var<workgroup> wg_gauss: array<u32, WORKGROUP_SIZE>;
var<workgroup> wg_touch: array<atomic<u32>, WORKGROUP_SIZE>;
var<workgroup> wg_done: atomic<u32>;
var<workgroup> wg_flag: u32;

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
    let px = (tile % tiles_x) * TILE_SIDE + t % TILE_SIDE;
    let py = (tile / tiles_x) * TILE_SIDE + t / TILE_SIDE;
    let inside = px < width && py < height;
    let pxf = f32(px);
    let pyf = f32(py);
    let range = ranges[tile];
    let len = range.y - range.x;

    var trans = 1.0;
    var color = vec3<f32>(0.0);
    var depth = 0.0;
    var last = 0u;
    var done = !inside;
    if (done) {
        atomicAdd(&wg_done, 1u);
    }
    for (var b0 = 0u; b0 < len; b0 += WORKGROUP_SIZE) {
        workgroupBarrier();
        if (t == 0u) {
            wg_flag = atomicLoad(&wg_done);
        }
        if (workgroupUniformLoad(&wg_flag) == WORKGROUP_SIZE) {
            break;
        }
        let p = b0 + t;
        if (p < len) {
            let g = gauss_of_slot[sorted_slots[range.x + p]];
            wg_a[t] = splats[3u * g];
            wg_b[t] = splats[3u * g + 1u];
            wg_c[t] = splats[3u * g + 2u];
            wg_gauss[t] = g;
        }
        atomicStore(&wg_touch[t], 0u);
        workgroupBarrier();
        let m = min(WORKGROUP_SIZE, len - b0);
        for (var j = 0u; j < m && !done; j++) {
            let a = wg_a[j];
            let cb = wg_b[j];
            let dx = a.x - pxf;
            let dy = a.y - pyf;
            let power = -0.5 * (cb.x * dx * dx + cb.z * dy * dy) - cb.y * dx * dy;
            if (power > 0.0) {
                continue;
            }
            let alpha = min(ALPHA_MAX, a.w * exp_splat(power));
            if (alpha < ALPHA_MIN) {
                continue;
            }
            let test_t = trans * (1.0 - alpha);
            if (test_t < TRANSMITTANCE_MIN) {
                done = true;
                atomicAdd(&wg_done, 1u);
                break;
            }
            let w = alpha * trans;
            color += wg_c[j].xyz * w;
            depth += a.z * w;
            if (test_t > TOUCHED_TRANSMITTANCE) {
                atomicAdd(&wg_touch[j], 1u);
            }
            trans = test_t;
            last = b0 + j + 1u;
        }
        workgroupBarrier();
        if (t < m) {
            let touches = atomicLoad(&wg_touch[t]);
            if (touches > 0u) {
                atomicAdd(&touched[wg_gauss[t]], touches);
            }
        }
    }
    if (inside) {
        let npix = width * height;
        let i = py * width + px;
        planes[i] = color.x + trans * frame.bg.x;
        planes[npix + i] = color.y + trans * frame.bg.y;
        planes[2u * npix + i] = color.z + trans * frame.bg.z;
        planes[3u * npix + i] = depth;
        planes[4u * npix + i] = 1.0 - trans;
        final_t[i] = trans;
        n_contrib[i] = last;
    }
}
