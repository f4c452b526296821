// sort_histogram.wgsl: pass 1 of 2 of one radix-sort digit (4 bits): per-block digit counts.
//
// Workgroup `block` counts the 16 digit values among keys[block * BLOCK_SIZE ..][..BLOCK_SIZE]
// (only indices < n) and writes them digit-major: histograms[digit * num_blocks + block].
// Digit-major is what makes the global step a plain exclusive scan (prefix_sum.wgsl): the scan of
// that array at (digit, block) is the number of keys with a smaller digit plus the keys with the
// same digit in earlier blocks, i.e. where this block's keys of that digit go in the output.
//
// Loads are strided (thread t takes i * 256 + t) for coalescing; order does not matter for a
// count. Counts are kept per thread in 16-bit packed counters and summed by a raking workgroup
// reduction, so there are no atomics at all (contended atomics are ~20x slower on lavapipe, and
// keys with many ties would contend on one counter).

struct SortParams {
    n: u32,
    num_blocks: u32,
    shift: u32,
    digit_mask: u32,
}

@group(0) @binding(0) var<uniform> params: SortParams;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> histograms: array<u32>;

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
    var counts: array<u32, 8>;
    for (var i = 0u; i < ELEMENTS_PER_THREAD; i++) {
        let index = base + i * WORKGROUP_SIZE + t;
        if (index < params.n) {
            count_digit(&counts, radix_digit(keys[index], params.shift, params.digit_mask));
        }
    }
    // Thread w < 8 holds the block's packed counters of digits 2w and 2w + 1.
    let packed = workgroup_reduce_packed(t, counts);
    if (t < PACKED_WORDS) {
        histograms[(2u * t) * params.num_blocks + block] = packed & 0xffffu;
        histograms[(2u * t + 1u) * params.num_blocks + block] = packed >> 16u;
    }
}
