// common.wgsl: constants and workgroup-wide scan/reduce helpers shared by the prefix-sum and
// radix-sort stages. The host prepends this file to each stage's source (WGSL has no #include),
// and checks in a unit test that the Rust mirrors of WORKGROUP_SIZE and BLOCK_SIZE agree.
//
// Layout choices:
// - 256 threads x 4 elements = a block of 1024 elements per workgroup: big enough that the
//   per-block bookkeeping (histograms, block sums) is small next to the data, small enough that a
//   block's counts fit 16-bit fields (see below) and its workgroup memory stays under the 16 KiB
//   WebGPU guarantees.
// - The helpers use only workgroup memory and barriers, never subgroup operations: they are
//   correct for any subgroup size (lavapipe 8, NVIDIA 32, AMD 64) and on adapters without
//   subgroups at all (GL llvmpipe). Every call must be in workgroup-uniform control flow.
// - Radix-digit counters are packed two per u32 (16 bits each): 16 digits take 8 words, so one
//   scan over 8 words ranks all 16 digits at once. A block has at most 1024 elements, so a
//   field never carries into its neighbour.

const WORKGROUP_SIZE: u32 = 256u;
const ELEMENTS_PER_THREAD: u32 = 4u;
const BLOCK_SIZE: u32 = 1024u;
const_assert BLOCK_SIZE == WORKGROUP_SIZE * ELEMENTS_PER_THREAD;
const_assert BLOCK_SIZE < 65536u;

const RADIX_BITS: u32 = 4u;
const RADIX: u32 = 16u;
// Words of 16-bit digit counters: RADIX / 2.
const PACKED_WORDS: u32 = 8u;
// The helpers below spell the packed-counter array as array<u32, 8>.
const_assert PACKED_WORDS == 8u && PACKED_WORDS * 2u == RADIX && RADIX == 1u << RADIX_BITS;

// Scratch shared by the helpers: word w of thread t lives at w * WORKGROUP_SIZE + t, so a step
// of the scan reads contiguous words across threads.
var<workgroup> wg_words: array<u32, 2048>;
const_assert PACKED_WORDS * WORKGROUP_SIZE == 2048u;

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

// Adds one to the 16-bit counter of `digit` in `counts`.
fn count_digit(counts: ptr<function, array<u32, 8>>, digit: u32) {
    (*counts)[digit >> 1u] += 1u << ((digit & 1u) * 16u);
}

// The 16-bit counter of `digit` in `counts`.
fn digit_count(counts: array<u32, 8>, digit: u32) -> u32 {
    return (counts[digit >> 1u] >> ((digit & 1u) * 16u)) & 0xffffu;
}

// Inclusive scan over the threads of the workgroup, word by word: thread t gets the sum of the
// values of threads 0..=t. Hillis-Steele: log2(256) = 8 steps, each reading the value `offset`
// threads back, with a barrier between the reads and the writes of a step.
fn workgroup_inclusive_scan_packed(t: u32, mine: array<u32, 8>) -> array<u32, 8> {
    var acc = mine;
    for (var w = 0u; w < PACKED_WORDS; w++) {
        wg_words[w * WORKGROUP_SIZE + t] = acc[w];
    }
    workgroupBarrier();
    for (var offset = 1u; offset < WORKGROUP_SIZE; offset <<= 1u) {
        var add: array<u32, 8>;
        if (t >= offset) {
            for (var w = 0u; w < PACKED_WORDS; w++) {
                add[w] = wg_words[w * WORKGROUP_SIZE + t - offset];
            }
        }
        workgroupBarrier();
        for (var w = 0u; w < PACKED_WORDS; w++) {
            acc[w] += add[w];
            wg_words[w * WORKGROUP_SIZE + t] = acc[w];
        }
        workgroupBarrier();
    }
    return acc;
}

// The same scan for one u32 per thread (uses the first WORKGROUP_SIZE words of the scratch).
fn workgroup_inclusive_scan(t: u32, mine: u32) -> u32 {
    var acc = mine;
    wg_words[t] = acc;
    workgroupBarrier();
    for (var offset = 1u; offset < WORKGROUP_SIZE; offset <<= 1u) {
        var add = 0u;
        if (t >= offset) {
            add = wg_words[t - offset];
        }
        workgroupBarrier();
        acc += add;
        wg_words[t] = acc;
        workgroupBarrier();
    }
    return acc;
}

// Sum over the threads of the workgroup, word by word (a tree: 8 halving steps); the totals are
// left in wg_words[w * WORKGROUP_SIZE], readable by every thread after the final barrier.
fn workgroup_reduce_packed(t: u32, mine: array<u32, 8>) {
    for (var w = 0u; w < PACKED_WORDS; w++) {
        wg_words[w * WORKGROUP_SIZE + t] = mine[w];
    }
    workgroupBarrier();
    for (var stride = WORKGROUP_SIZE / 2u; stride > 0u; stride >>= 1u) {
        if (t < stride) {
            for (var w = 0u; w < PACKED_WORDS; w++) {
                wg_words[w * WORKGROUP_SIZE + t] += wg_words[w * WORKGROUP_SIZE + t + stride];
            }
        }
        workgroupBarrier();
    }
}

// The same sum for one u32 per thread; every thread gets the total.
fn workgroup_reduce(t: u32, mine: u32) -> u32 {
    wg_words[t] = mine;
    workgroupBarrier();
    for (var stride = WORKGROUP_SIZE / 2u; stride > 0u; stride >>= 1u) {
        if (t < stride) {
            wg_words[t] += wg_words[t + stride];
        }
        workgroupBarrier();
    }
    return wg_words[0];
}
