// emit_keys.wgsl: the sort keys of every Gaussian-tile intersection, and the re-keying between
// the two sorts.
//
// WGSL has no 64-bit integers, so the CPU's key (tile, depth bits, index) is sorted in two
// stable 32-bit passes:
// 1. `emit`: Gaussian i writes its tiles, row-major within its rectangle, at slots
//    offsets[i] .. offsets[i] + counts[i] (the exclusive scan of the tile counts). Slots are thus
//    in (index, tile) order. Key = the bit pattern of the camera-space z as an f32 (positive, so
//    its bits sort like its value), value = the slot. A stable sort on the 32 key bits gives the
//    order (depth, index).
// 2. `tile_keys`: after that sort, each key is replaced in place by its slot's tile id; a stable
//    sort on ceil(log2(tiles)) bits then gives (tile, depth, index): the CPU's total order.
// The slot is the value throughout because it is the unit of the backward: the gradient of one
// (tile, Gaussian) pair lives at its slot, and a Gaussian's slots are contiguous.
//
// One thread per Gaussian for `emit` (a Gaussian's slots are contiguous, so its writes are
// too), one per intersection for `tile_keys`.

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> splats: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> rects: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> counts: array<u32>;
@group(0) @binding(4) var<storage, read> offsets: array<u32>;
@group(0) @binding(5) var<storage, read_write> keys: array<u32>;
@group(0) @binding(6) var<storage, read_write> values: array<u32>;
@group(0) @binding(7) var<storage, read_write> tile_of_slot: array<u32>;
@group(0) @binding(8) var<storage, read_write> gauss_of_slot: array<u32>;

@compute @workgroup_size(WORKGROUP_SIZE)
fn emit(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = linear_workgroup(wid, nwg) * WORKGROUP_SIZE + t;
    if (i >= frame.size2.x || counts[i] == 0u) {
        return;
    }
    let r = rects[i];
    let x0 = r.x & 0xffffu;
    let x1 = r.x >> 16u;
    let y0 = r.y & 0xffffu;
    let y1 = r.y >> 16u;
    let depth_bits = bitcast<u32>(splats[3u * i].z);
    var slot = offsets[i];
    for (var ty = y0; ty < y1; ty++) {
        for (var tx = x0; tx < x1; tx++) {
            keys[slot] = depth_bits;
            values[slot] = slot;
            tile_of_slot[slot] = ty * frame.size.z + tx;
            gauss_of_slot[slot] = i;
            slot++;
        }
    }
}

@compute @workgroup_size(WORKGROUP_SIZE)
fn tile_keys(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let p = linear_workgroup(wid, nwg) * WORKGROUP_SIZE + t;
    if (p >= frame.size2.w) {
        return;
    }
    keys[p] = tile_of_slot[values[p]];
}
