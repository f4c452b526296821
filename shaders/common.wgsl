// common.wgsl: constants and workgroup-wide scan/reduce helpers shared by the prefix-sum and
// radix-sort stages, then (second part) the rasterizer's constants, uniform and projection
// maths. The host prepends this file to each stage's source (WGSL has no #include), and unit
// tests check that its Rust mirrors of these constants agree.
//
// Layout choices:
// - 256 threads x 16 elements = a block of 4096 elements per workgroup. Per-workgroup overhead
//   dominates on lavapipe (4 elements per thread made the sort 4x slower there), and long
//   per-thread runs are the usual choice on GPUs too (Onesweep uses 15). The block needs ~25 KiB
//   of workgroup memory; on an adapter with less than 32 KiB the host rewrites the
//   ELEMENTS_PER_THREAD line below to 4 (~13 KiB, within the 16 KiB WebGPU guarantees).
// - A block's digit counts fit 16-bit fields (see below) for any of these sizes.
// - The helpers use only workgroup memory and barriers, never subgroup operations: they are
//   correct for any subgroup size (lavapipe 8, NVIDIA 32, AMD 64) and on adapters without
//   subgroups at all (GL llvmpipe). Every call must be in workgroup-uniform control flow.
// - Radix-digit counters are packed two per u32 (16 bits each): 16 digits take 8 words, so one
//   scan over 8 words ranks all 16 digits at once. A block has at most 4096 elements (asserted
//   below < 65536), so a field never carries into its neighbour.

const WORKGROUP_SIZE: u32 = 256u;
const ELEMENTS_PER_THREAD: u32 = 16u;
const BLOCK_SIZE: u32 = WORKGROUP_SIZE * ELEMENTS_PER_THREAD;
const_assert BLOCK_SIZE < 65536u;

const RADIX_BITS: u32 = 4u;
const RADIX: u32 = 16u;
// Words of 16-bit digit counters: RADIX / 2.
const PACKED_WORDS: u32 = 8u;
// The helpers below spell the packed-counter array as array<u32, 8>.
const_assert PACKED_WORDS == 8u && PACKED_WORDS * 2u == RADIX && RADIX == 1u << RADIX_BITS;

// The linear index of this workgroup in a 2D dispatch grid (one dimension holds at most 65535
// workgroups, so large inputs spread over y; the host sizes x so the surplus is under one row).
fn linear_workgroup(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// The radix digit of `key` at `shift`, restricted by `mask` (the last pass of a sort over a
// number of bits that is not a multiple of 4 uses a narrower mask).
fn radix_digit(key: u32, shift: u32, mask: u32) -> u32 {
    return (key >> shift) & mask;
}

// Adds one to the 16-bit counter of `digit` in `counts`. Every word is visited with a select
// rather than indexed by the digit: an index that differs between threads forces the array out
// of registers into local memory on GPUs, while constant indices after unrolling keep it in
// registers (8 selects per key are cheap next to a local-memory round trip).
fn count_digit(counts: ptr<function, array<u32, 8>>, digit: u32) {
    let word = digit >> 1u;
    let one = 1u << ((digit & 1u) * 16u);
    for (var w = 0u; w < PACKED_WORDS; w++) {
        (*counts)[w] += select(0u, one, w == word);
    }
}

// The 16-bit counter of `digit` in `counts` (selects, for the reason above).
fn digit_count(counts: array<u32, 8>, digit: u32) -> u32 {
    let word = digit >> 1u;
    var packed = 0u;
    for (var w = 0u; w < PACKED_WORDS; w++) {
        packed = select(packed, counts[w], w == word);
    }
    return (packed >> ((digit & 1u) * 16u)) & 0xffffu;
}

// Workgroup scans and reductions are "raking": after one barrier, a few threads each run
// sequentially over a segment of 16 threads' values, then fewer still combine the 16 segment
// totals. Three barriers per scan instead of the 16 of a Hillis-Steele scan; barriers are what
// costs on lavapipe, which runs a workgroup as coroutines of 8 lanes switched at every barrier,
// and they are not free on hardware either.
const RAKE_SEGMENT: u32 = 16u;
const RAKE_SEGMENTS: u32 = 16u;
const_assert RAKE_SEGMENT * RAKE_SEGMENTS == WORKGROUP_SIZE;

// Word w of thread t lives at scan_slot(w, t): one padding word after every segment, so the 16
// raking threads of a word start on different memory banks (stride 17, odd).
const SLOTS_PER_WORD: u32 = 272u;
const_assert SLOTS_PER_WORD == WORKGROUP_SIZE + RAKE_SEGMENTS;
var<workgroup> wg_words: array<u32, 2176>;
const_assert PACKED_WORDS * SLOTS_PER_WORD == 2176u;
// Per word and segment: the segment total, then its exclusive offset within the word.
var<workgroup> wg_segments: array<u32, 128>;
const_assert PACKED_WORDS * RAKE_SEGMENTS == 128u;

fn scan_slot(w: u32, t: u32) -> u32 {
    return w * SLOTS_PER_WORD + t + t / RAKE_SEGMENT;
}

// Phase 1 of the raking helpers over `words` words: thread r < words * 16 scans segment r % 16 of
// word r / 16 in place (inclusive) and records its total. Call after the values are stored and a
// barrier; uniform control flow is not needed inside (no barrier here).
fn rake_segments(t: u32, words: u32, store_prefix: bool) {
    if (t < words * RAKE_SEGMENTS) {
        let w = t / RAKE_SEGMENTS;
        let first = scan_slot(w, (t % RAKE_SEGMENTS) * RAKE_SEGMENT);
        var acc = 0u;
        for (var i = 0u; i < RAKE_SEGMENT; i++) {
            acc += wg_words[first + i];
            if (store_prefix) {
                wg_words[first + i] = acc;
            }
        }
        wg_segments[t] = acc;
    }
}

// Inclusive scan over the threads of the workgroup, word by word: thread t gets, per word, the
// sum of the values of threads 0..=t. Call at most once per dispatch (the result is read from
// the scratch after the last barrier).
fn workgroup_inclusive_scan_packed(t: u32, mine: array<u32, 8>) -> array<u32, 8> {
    for (var w = 0u; w < PACKED_WORDS; w++) {
        wg_words[scan_slot(w, t)] = mine[w];
    }
    workgroupBarrier();
    rake_segments(t, PACKED_WORDS, true);
    workgroupBarrier();
    if (t < PACKED_WORDS) {
        var acc = 0u;
        for (var s = 0u; s < RAKE_SEGMENTS; s++) {
            let total = wg_segments[t * RAKE_SEGMENTS + s];
            wg_segments[t * RAKE_SEGMENTS + s] = acc;
            acc += total;
        }
    }
    workgroupBarrier();
    var out: array<u32, 8>;
    for (var w = 0u; w < PACKED_WORDS; w++) {
        out[w] = wg_words[scan_slot(w, t)] + wg_segments[w * RAKE_SEGMENTS + t / RAKE_SEGMENT];
    }
    return out;
}

// The same scan for one u32 per thread (word 0 of the scratch). At most once per dispatch.
fn workgroup_inclusive_scan(t: u32, mine: u32) -> u32 {
    wg_words[scan_slot(0u, t)] = mine;
    workgroupBarrier();
    rake_segments(t, 1u, true);
    workgroupBarrier();
    if (t == 0u) {
        var acc = 0u;
        for (var s = 0u; s < RAKE_SEGMENTS; s++) {
            let total = wg_segments[s];
            wg_segments[s] = acc;
            acc += total;
        }
    }
    workgroupBarrier();
    return wg_words[scan_slot(0u, t)] + wg_segments[t / RAKE_SEGMENT];
}

// Sum over the threads of the workgroup, word by word. The totals are returned to threads
// t < 8 (thread t gets word t's total; other threads get 0). At most once per dispatch.
fn workgroup_reduce_packed(t: u32, mine: array<u32, 8>) -> u32 {
    for (var w = 0u; w < PACKED_WORDS; w++) {
        wg_words[scan_slot(w, t)] = mine[w];
    }
    workgroupBarrier();
    rake_segments(t, PACKED_WORDS, false);
    workgroupBarrier();
    var total = 0u;
    if (t < PACKED_WORDS) {
        for (var s = 0u; s < RAKE_SEGMENTS; s++) {
            total += wg_segments[t * RAKE_SEGMENTS + s];
        }
    }
    return total;
}

// The same sum for one u32 per thread; the total is returned to thread 0 (others get 0).
fn workgroup_reduce(t: u32, mine: u32) -> u32 {
    wg_words[scan_slot(0u, t)] = mine;
    workgroupBarrier();
    rake_segments(t, 1u, false);
    workgroupBarrier();
    var total = 0u;
    if (t == 0u) {
        for (var s = 0u; s < RAKE_SEGMENTS; s++) {
            total += wg_segments[s];
        }
    }
    return total;
}

// ---------------------------------------------------------------------------------------------
// Rasterizer: what the stages project, emit_keys, tile_ranges, rasterize, rasterize_backward,
// project_backward and reduce share. The maths is that of src/render/mod.rs and the CPU reference
// (src/render/cpu/); comments there say why, comments here say where the GPU differs.
//
// Buffer layouts (all arrays of vec4 so a Gaussian's data is one or a few 16-byte loads):
// - params: 4 x vec4 per Gaussian, as uploaded: (mean, opacity logit), (q w x y z),
//   (log-scale, 0), (rgb, 0);
// - splats: 3 x vec4 per Gaussian, written by the projection: (u, v, depth z, opacity),
//   (conic A, B, C, footprint half-extent x), (clamped rgb, footprint half-extent y).
// Constants are written as WGSL const expressions, which round exactly like Rust's f32 constants.

const TILE_SIDE: u32 = 16u;
const ALPHA_MAX: f32 = 0.99;
const ALPHA_MIN: f32 = 1.0 / 255.0;
const TRANSMITTANCE_MIN: f32 = 1e-4;
const TOUCHED_TRANSMITTANCE: f32 = 0.5;
const COV2D_DILATION: f32 = 0.3;
const MIN_QUATERNION_NORM2: f32 = 1e-24;
// Per-entry screen-space gradient: d/du, d/dv, d/dA, d/dB, d/dC, d/dopacity, d/drgb, d/dz.
const SPLAT_GRAD_LEN: u32 = 10u;
// A large finite stand-in for an unbounded footprint (no infinities in uniforms or shaders).
const UNBOUNDED: f32 = 3.0e38;

// The camera and per-call constants (one uniform per rasterizer, rewritten every call).
struct Frame {
    // Rows of R_cw with t_cw in w.
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    // fx, fy, cx, cy.
    intr: vec4<f32>,
    // Tangent clamp range of x/z (lo, hi) and y/z (lo, hi); used when size2.y != 0.
    lim: vec4<f32>,
    // Background rgb, near plane.
    bg: vec4<f32>,
    // width, height, tiles_x, tiles_y.
    size: vec4<u32>,
    // Gaussians, tangent clamp on (0/1), deterministic backward (0/1), intersections.
    size2: vec4<u32>,
    // Backward only: write per-Gaussian parameter gradients (0/1; a pose-only request skips
    // them), then unused.
    mode: vec4<u32>,
}

// Neither NaN nor infinite, by the exponent bits: shader compilers may assume comparisons never
// see a NaN, bit tests they cannot fold away.
fn finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn finite3(v: vec3<f32>) -> bool {
    return finite(v.x) && finite(v.y) && finite(v.z);
}

// e^x for the splat exponent, the CPU's f32 scheme (src/render/cpu/float.rs: Cody-Waite range
// reduction and its degree-7 polynomial), so alpha-threshold decisions agree with the CPU far
// more often than with the driver's exp (NVIDIA's is an ex2.approx of a few ulps). NaN maps to
// the lower bound as on the CPU.
fn exp_splat(x_in: f32) -> f32 {
    var x = select(-87.33655, x_in, x_in > -87.33655);
    x = select(88.0, x, x < 88.0);
    // round() is round-half-to-even, what the CPU's 1.5 * 2^23 trick does.
    let n = round(x * 1.4426950408889634);
    let r = (x - n * 0.6933594) - n * -2.1219444e-4;
    let p = ((((1.9875691e-4 * r + 1.3982e-3) * r + 8.333452e-3) * r + 4.1665796e-2) * r
        + 1.6666665e-1) * r + 0.5;
    let y = p * r * r + r + 1.0;
    return y * bitcast<f32>(u32(i32(n) + 127) << 23u);
}

// Rotation matrix rows of a unit quaternion (w, x, y, z).
fn quat_rows(q: vec4<f32>) -> array<vec3<f32>, 3> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    return array<vec3<f32>, 3>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)),
        vec3<f32>(2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)),
        vec3<f32>(2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

fn cam_from_world(f: Frame, p: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(
        f.r0.x * p.x + f.r0.y * p.y + f.r0.z * p.z + f.r0.w,
        f.r1.x * p.x + f.r1.y * p.y + f.r1.z * p.z + f.r1.w,
        f.r2.x * p.x + f.r2.y * p.y + f.r2.z * p.z + f.r2.w,
    );
}

// The chain between a Gaussian's parameters and its 2D covariance (cpu/projection.rs `chain`),
// shared by the forward and the backward projection so both evaluate the same numbers.
struct Chain {
    inv_z: f32,
    tan: vec2<f32>,
    j00: f32,
    j02: f32,
    j11: f32,
    j12: f32,
    // T = J W (2 rows), R (3 rows), M = R S (3 rows), N = T M (2 rows).
    t0: vec3<f32>,
    t1: vec3<f32>,
    r: array<vec3<f32>, 3>,
    m: array<vec3<f32>, 3>,
    n0: vec3<f32>,
    n1: vec3<f32>,
    // Bit 0: x/z clamped, bit 1: y/z clamped.
    flags: u32,
}

fn make_chain(f: Frame, p_c: vec3<f32>, q: vec4<f32>, s: vec3<f32>) -> Chain {
    var ch: Chain;
    ch.inv_z = 1.0 / p_c.z;
    let rx = p_c.x * ch.inv_z;
    let ry = p_c.y * ch.inv_z;
    var tx = rx;
    var ty = ry;
    ch.flags = 0u;
    if (f.size2.y != 0u) {
        if (rx < f.lim.x || rx > f.lim.y) {
            ch.flags |= 1u;
        }
        if (ry < f.lim.z || ry > f.lim.w) {
            ch.flags |= 2u;
        }
        tx = min(max(rx, f.lim.x), f.lim.y);
        ty = min(max(ry, f.lim.z), f.lim.w);
    }
    ch.tan = vec2<f32>(tx, ty);
    let fx = f.intr.x;
    let fy = f.intr.y;
    ch.j00 = fx * ch.inv_z;
    ch.j02 = -(fx * tx) * ch.inv_z;
    ch.j11 = fy * ch.inv_z;
    ch.j12 = -(fy * ty) * ch.inv_z;
    let w0 = f.r0.xyz;
    let w1 = f.r1.xyz;
    let w2 = f.r2.xyz;
    ch.t0 = ch.j00 * w0 + ch.j02 * w2;
    ch.t1 = ch.j11 * w1 + ch.j12 * w2;
    ch.r = quat_rows(q);
    ch.m = array<vec3<f32>, 3>(ch.r[0] * s, ch.r[1] * s, ch.r[2] * s);
    ch.n0 = ch.t0.x * ch.m[0] + ch.t0.y * ch.m[1] + ch.t0.z * ch.m[2];
    ch.n1 = ch.t1.x * ch.m[0] + ch.t1.y * ch.m[1] + ch.t1.z * ch.m[2];
    return ch;
}
