// sort_scatter.wgsl: pass 2 of 2 of one radix-sort digit: the stable scatter.
//
// Workgroup `block` moves each of its (key, value) pairs to
//     offsets[digit * num_blocks + block] + rank,
// where offsets is the exclusive scan of sort_histogram's output and rank is the number of
// earlier pairs of the same block with the same digit. Ranking in index order is what makes the
// sort stable (LSD radix sort needs every pass stable, and the rasterizer relies on it to keep
// the depth order within a tile after sorting by tile id).
//
// How the rank is found without atomics or subgroup operations:
// - keys are staged in workgroup memory with coalesced loads, then thread t owns the contiguous
//   run of block positions [t E, (t + 1) E), E = ELEMENTS_PER_THREAD, so "earlier in the block"
//   = "in a lower thread, or earlier in my run";
// - each thread counts the digits of its run in 16-bit packed counters (8 words for 16 digits);
// - one workgroup exclusive scan of those 8 words gives, for every digit at once, how many keys
//   of that digit lower threads hold; walking the run in order adds the in-run part.
// The histogram and scatter passes count exactly the same keys (indices < n, same digit
// function), so the offsets they imply agree.

struct SortParams {
    n: u32,
    num_blocks: u32,
    shift: u32,
    digit_mask: u32,
}

@group(0) @binding(0) var<uniform> params: SortParams;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
@group(0) @binding(2) var<storage, read> values_in: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> values_out: array<u32>;

var<workgroup> wg_keys: array<u32, BLOCK_SIZE>;
// This block's output start per digit, read once from `offsets`.
var<workgroup> wg_digit_start: array<u32, RADIX>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn main(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block = linear_workgroup(wid, nwg);
    if (block >= params.num_blocks) {
        return;
    }
    let base = block * BLOCK_SIZE;
    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        let index = base + i * WORKGROUP_SIZE + t;
        var key = 0u;
        if (index < params.n) {
            key = keys_in[index];
        }
        wg_keys[i * WORKGROUP_SIZE + t] = key;
    }
    if (t < RADIX) {
        wg_digit_start[t] = offsets[t * params.num_blocks + block];
    }
    workgroupBarrier();

    let run = t * ELEMENTS_PER_THREAD;
    var run_keys: array<u32, ELEMENTS_PER_THREAD>;
    var counts: array<u32, 8>;
    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        run_keys[i] = wg_keys[run + i];
        if (base + run + i < params.n) {
            count_digit(&counts, radix_digit(run_keys[i], params.shift, params.digit_mask));
        }
    }
    let inclusive = workgroup_inclusive_scan_packed(t, counts);
    var ranks: array<u32, 8>;
    for (var w = 0u; w < PACKED_WORDS; w++) {
        ranks[w] = inclusive[w] - counts[w];
    }

    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        let index = base + run + i;
        if (index < params.n) {
            let key = run_keys[i];
            let digit = radix_digit(key, params.shift, params.digit_mask);
            let destination = wg_digit_start[digit] + digit_count(ranks, digit);
            keys_out[destination] = key;
            values_out[destination] = values_in[index];
            count_digit(&ranks, digit);
        }
    }
}
