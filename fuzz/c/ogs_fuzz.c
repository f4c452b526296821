/* A libFuzzer harness in C against the installed C ABI (libopengs_slam.so), as an integrator's
 * code would call it: the first bytes choose a call (ogs_create with a TOML file and struct
 * fields, or ogs_push_frame / ogs_push_frame_with_pose on a live instance with arbitrary size,
 * stride, format, length, timestamp, mask and pose), the rest fill it. Buffers are the
 * harness's own and `data_len` never exceeds them, so what it finds is the library's. A crash
 * is a signal or sanitizer report, OGS_STATUS_PANIC, or a refusal without a message.
 *
 * Built by scripts/fuzz_c with clang -fsanitize=fuzzer,address. The library itself is not
 * instrumented (Rust, built by cargo): coverage guides by this file's branches only, and
 * AddressSanitizer checks this file's accesses and the library's heap through malloc. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "opengs_slam.h"

#define CAM_W 32u
#define CAM_H 24u

typedef struct {
    const uint8_t *p;
    size_t n;
} Bytes;

static uint64_t take(Bytes *b, unsigned bytes) {
    uint64_t v = 0;
    for (unsigned i = 0; i < bytes && b->n > 0; i++, b->p++, b->n--) v |= (uint64_t)*b->p << (8 * i);
    return v;
}

static void check(OgsStatus s) {
    if (s == OGS_STATUS_PANIC) {
        fprintf(stderr, "OGS_STATUS_PANIC: %s\n", ogs_last_error());
        abort();
    }
    if (s != OGS_STATUS_OK && ogs_last_error()[0] == '\0') {
        fprintf(stderr, "status %d without a message\n", (int)s);
        abort();
    }
}

static OgsConfig base_config(void) {
    OgsConfig c;
    memset(&c, 0, sizeof c);
    c.struct_size = sizeof c;
    if (ogs_config_default(&c) != OGS_STATUS_OK) abort();
    c.preset = OGS_PRESET_CI;
    c.camera.width = CAM_W;
    c.camera.height = CAM_H;
    c.camera.fx = 30.0;
    c.camera.fy = 30.0;
    c.camera.cx = 15.5;
    c.camera.cy = 11.5;
    c.threads = 1;
    return c;
}

static OgsSlam *live(void) {
    static OgsSlam *slam = NULL;
    if (!slam) {
        OgsConfig c = base_config();
        if (ogs_create(&c, &slam) != OGS_STATUS_OK) abort();
    }
    return slam;
}

static void fuzz_create(Bytes *b) {
    OgsConfig c = base_config();
    char path[64];
    c.preset = (uint32_t)take(b, 1) % 6;
    c.backend = (uint32_t)take(b, 1) % 5;
    c.deterministic = (int32_t)(take(b, 1) % 4) - 1;
    c.async_mapping = (int32_t)(take(b, 1) % 4) - 1;
    c.camera.width = (uint32_t)take(b, 2);
    c.camera.height = (uint32_t)take(b, 2);
    c.max_gaussians = take(b, 4);
    if (take(b, 1) & 1) {
        snprintf(path, sizeof path, "/tmp/ogs-fuzz-c-%d.toml", (int)getpid());
        FILE *f = fopen(path, "wb");
        if (!f) abort();
        fwrite(b->p, 1, b->n, f);
        fclose(f);
        c.config_toml_path = path;
    }
    /* Cameras the library accepts but would take a while to set up are skipped. */
    if ((uint64_t)c.camera.width * c.camera.height > 65536) return;
    OgsSlam *slam = NULL;
    OgsStatus s = ogs_create(&c, &slam);
    check(s);
    if (s == OGS_STATUS_OK) ogs_destroy(slam);
    else if (slam) abort();
}

static void fuzz_push(Bytes *b) {
    static uint8_t buf[64 * 64 * 4 + 64];
    static uint8_t mask_buf[CAM_W * CAM_H];
    unsigned mode = (unsigned)take(b, 1);
    OgsImage img, mask;
    uint32_t exact_w = (mode & 1) ? CAM_W : (uint32_t)take(b, 1) % 70;
    uint32_t exact_h = (mode & 2) ? CAM_H : (uint32_t)take(b, 1) % 70;
    uint32_t format = (uint32_t)take(b, 1) % 5;
    size_t bpp = format == 0 ? 1 : format == 3 ? 4 : 3;
    img.width = exact_w;
    img.height = exact_h;
    img.format = format;
    img.stride_bytes = (mode & 4) ? exact_w * bpp : (size_t)take(b, 2);
    img.data_len = (size_t)take(b, 2) % (sizeof buf + 1);
    img.data = (mode & 8) ? NULL : buf;
    memset(mask_buf, (int)take(b, 1), sizeof mask_buf);
    mask.data = mask_buf;
    mask.data_len = sizeof mask_buf;
    mask.width = (mode & 16) ? CAM_W : (uint32_t)take(b, 1);
    mask.height = CAM_H;
    mask.stride_bytes = CAM_W;
    mask.format = (uint32_t)take(b, 1) % 2;
    int64_t t = (int64_t)take(b, 8);
    double pose[16];
    for (int i = 0; i < 16; i++) {
        uint64_t bits = take(b, 8);
        memcpy(&pose[i], &bits, sizeof bits);
    }
    size_t fill = b->n < sizeof buf ? b->n : sizeof buf;
    for (size_t i = 0; i < sizeof buf; i++) buf[i] = fill ? b->p[i % fill] : (uint8_t)(i * 37);
    OgsFrameResult r;
    OgsStatus s = (mode & 32)
        ? ogs_push_frame_with_pose(live(), &img, t, pose, (mode & 64) ? &mask : NULL, &r)
        : ogs_push_frame(live(), &img, t, (mode & 64) ? &mask : NULL, &r);
    check(s);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    Bytes b = {data, size};
    if (take(&b, 1) % 4 == 0) fuzz_create(&b);
    else fuzz_push(&b);
    return 0;
}
