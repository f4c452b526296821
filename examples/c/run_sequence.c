/*
 * run_sequence: runs a KITTI-layout sequence of binary PPM (P6) or PGM (P5, 8-bit) frames
 * through the opengs-slam C API and writes the trajectory (TUM format).
 *
 *   run_sequence SEQ_DIR OUT_TRAJECTORY [--frames N] [--preset reference|paper|cpu|ci]
 *                [--intrinsics FX FY CX CY] [--map OUT.ply] [--soak-csv OUT.csv]
 *
 * SEQ_DIR is what `opengs synth --ppm --layout kitti --out DIR` writes under DIR/sequences/00:
 * image_2/NNNNNN.ppm, times.txt (seconds) and calib.txt (P2: the 3x4 projection K [I | 0]).
 * The intrinsics come from calib.txt unless given; the image size from the first frame.
 * After the run it also checks that a repeated timestamp is refused (bad input through the C
 * API) and renders one view. With --soak-csv it writes, after every frame, the process's resident
 * set size and what `ogs_poll_status` reports (the C side of `scripts/soak`).
 */
#include "opengs_slam.h"

#include <errno.h>
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    uint8_t *data;
    size_t len;
    uint32_t width, height, channels;
} Image;

static void log_to_stderr(void *user_data, uint32_t level, const char *target,
                          const char *message) {
    static const char *names[] = {"off", "error", "warn", "info", "debug", "trace"};
    (void)user_data;
    fprintf(stderr, "[%s %s] %s\n", level <= 5 ? names[level] : "?", target, message);
}

/* Skips whitespace and '#' comments between Netpbm header tokens. */
static int skip_space(FILE *f) {
    int c;
    for (;;) {
        c = fgetc(f);
        if (c == '#') {
            while (c != '\n' && c != EOF) c = fgetc(f);
        } else if (c != ' ' && c != '\t' && c != '\n' && c != '\r') {
            return c;
        }
    }
}

static int read_uint(FILE *f, uint32_t *out) {
    int c = skip_space(f);
    uint64_t v = 0;
    int digits = 0;
    while (c >= '0' && c <= '9') {
        v = v * 10 + (uint64_t)(c - '0');
        if (v > 65535) return -1;
        digits++;
        c = fgetc(f);
    }
    if (digits == 0) return -1;
    *out = (uint32_t)v; /* c is the single whitespace byte after the number */
    return 0;
}

/* Reads a binary 8-bit PPM (P6) or PGM (P5). Returns 0 on success. */
static int read_netpbm(const char *path, Image *img) {
    FILE *f = fopen(path, "rb");
    uint32_t maxval = 0;
    int magic1, magic2;
    if (!f) {
        fprintf(stderr, "cannot open %s: %s\n", path, strerror(errno));
        return -1;
    }
    magic1 = fgetc(f);
    magic2 = fgetc(f);
    if (magic1 != 'P' || (magic2 != '6' && magic2 != '5') || read_uint(f, &img->width) ||
        read_uint(f, &img->height) || read_uint(f, &maxval) || maxval != 255 || img->width == 0 ||
        img->height == 0) {
        fprintf(stderr, "%s: not an 8-bit binary PPM/PGM\n", path);
        fclose(f);
        return -1;
    }
    img->channels = magic2 == '6' ? 3 : 1;
    img->len = (size_t)img->width * img->height * img->channels;
    img->data = malloc(img->len);
    if (!img->data || fread(img->data, 1, img->len, f) != img->len) {
        fprintf(stderr, "%s: truncated pixel data\n", path);
        free(img->data);
        img->data = NULL;
        fclose(f);
        return -1;
    }
    fclose(f);
    return 0;
}

/* Reads fx, fy, cx, cy from the P2 line of a KITTI calib.txt. */
static int read_calib(const char *path, double *fx, double *fy, double *cx, double *cy) {
    char line[1024];
    FILE *f = fopen(path, "r");
    int found = -1;
    if (!f) {
        fprintf(stderr, "cannot open %s: %s\n", path, strerror(errno));
        return -1;
    }
    while (fgets(line, sizeof line, f)) {
        double p[12];
        if (strncmp(line, "P2:", 3) != 0) continue;
        if (sscanf(line + 3, "%lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf %lf", &p[0], &p[1],
                   &p[2], &p[3], &p[4], &p[5], &p[6], &p[7], &p[8], &p[9], &p[10],
                   &p[11]) == 12) {
            *fx = p[0];
            *cx = p[2];
            *fy = p[5];
            *cy = p[6];
            found = 0;
        }
        break;
    }
    fclose(f);
    if (found) fprintf(stderr, "%s: no P2 line with 12 numbers\n", path);
    return found;
}

/* The resident set size of this process in bytes (Linux /proc/self/statm), 0 elsewhere. */
static uint64_t rss_bytes(void) {
    unsigned long long pages_total = 0, pages_resident = 0;
    FILE *f = fopen("/proc/self/statm", "r");
    if (!f) return 0;
    if (fscanf(f, "%llu %llu", &pages_total, &pages_resident) != 2) pages_resident = 0;
    fclose(f);
    return (uint64_t)pages_resident * 4096u;
}

static int check(OgsStatus s, const char *what) {
    if (s != OGS_STATUS_OK) {
        fprintf(stderr, "%s failed (%d): %s\n", what, (int)s, ogs_last_error());
        return -1;
    }
    return 0;
}

static int parse_preset(const char *name, uint32_t *out) {
    static const char *names[] = {"reference", "paper", "cpu", "ci"};
    static const uint32_t values[] = {OGS_PRESET_REFERENCE, OGS_PRESET_PAPER, OGS_PRESET_CPU,
                                      OGS_PRESET_CI};
    for (size_t i = 0; i < 4; i++) {
        if (strcmp(name, names[i]) == 0) {
            *out = values[i];
            return 0;
        }
    }
    return -1;
}

int main(int argc, char **argv) {
    const char *seq, *traj_path, *map_path = NULL, *soak_path = NULL;
    FILE *soak = NULL;
    long max_frames = -1;
    uint32_t preset = OGS_PRESET_CI;
    double fx = 0, fy = 0, cx = 0, cy = 0;
    int have_k = 0, rc = 1;
    char path[4096];
    FILE *times = NULL, *out = NULL;
    OgsSlam *slam = NULL;
    OgsConfig config;
    OgsFrameResult *traj = NULL;
    Image first = {0};
    size_t count = 0;

    if (argc < 3) {
        fprintf(stderr,
                "usage: %s SEQ_DIR OUT_TRAJECTORY [--frames N] [--preset NAME] "
                "[--intrinsics FX FY CX CY] [--map OUT.ply]\n",
                argv[0]);
        return 2;
    }
    seq = argv[1];
    traj_path = argv[2];
    for (int i = 3; i < argc; i++) {
        if (strcmp(argv[i], "--frames") == 0 && i + 1 < argc) {
            max_frames = strtol(argv[++i], NULL, 10);
        } else if (strcmp(argv[i], "--preset") == 0 && i + 1 < argc) {
            if (parse_preset(argv[++i], &preset)) {
                fprintf(stderr, "unknown preset %s\n", argv[i]);
                return 2;
            }
        } else if (strcmp(argv[i], "--intrinsics") == 0 && i + 4 < argc) {
            fx = atof(argv[i + 1]);
            fy = atof(argv[i + 2]);
            cx = atof(argv[i + 3]);
            cy = atof(argv[i + 4]);
            have_k = 1;
            i += 4;
        } else if (strcmp(argv[i], "--map") == 0 && i + 1 < argc) {
            map_path = argv[++i];
        } else if (strcmp(argv[i], "--soak-csv") == 0 && i + 1 < argc) {
            soak_path = argv[++i];
        } else {
            fprintf(stderr, "unknown argument %s\n", argv[i]);
            return 2;
        }
    }

    printf("opengs-slam %s (ABI %d)\n", ogs_version(), OGS_ABI_VERSION);
    if (check(ogs_set_log_callback(log_to_stderr, NULL, OGS_LOG_LEVEL_INFO),
              "ogs_set_log_callback"))
        return 1;

    snprintf(path, sizeof path, "%s/calib.txt", seq);
    if (!have_k && read_calib(path, &fx, &fy, &cx, &cy)) return 1;
    snprintf(path, sizeof path, "%s/image_2/%06d.ppm", seq, 0);
    if (read_netpbm(path, &first)) return 1;

    config.struct_size = sizeof config;
    if (check(ogs_config_default(&config), "ogs_config_default")) goto done;
    config.preset = preset;
    config.camera.fx = fx;
    config.camera.fy = fy;
    config.camera.cx = cx;
    config.camera.cy = cy;
    config.camera.width = first.width;
    config.camera.height = first.height;
    config.backend = OGS_BACKEND_CPU;
    if (check(ogs_create(&config, &slam), "ogs_create")) goto done;
    if (soak_path) {
        soak = fopen(soak_path, "w");
        if (!soak) {
            fprintf(stderr, "cannot write %s: %s\n", soak_path, strerror(errno));
            goto done;
        }
        fprintf(soak, "frame,rss_bytes,gaussians,map_bytes,keyframes,tracking_ms,mapper_state,"
                      "state,keyframe\n");
    }

    snprintf(path, sizeof path, "%s/times.txt", seq);
    times = fopen(path, "r");
    if (!times) {
        fprintf(stderr, "cannot open %s: %s\n", path, strerror(errno));
        goto done;
    }
    {
        double t_s;
        long n = 0;
        int64_t last_ns = 0;
        while ((max_frames < 0 || n < max_frames) && fscanf(times, "%lf", &t_s) == 1) {
            Image img = {0};
            OgsImage view;
            OgsFrameResult r;
            int64_t t_ns = (int64_t)llround(t_s * 1e9);
            snprintf(path, sizeof path, "%s/image_2/%06ld.ppm", seq, n);
            if (read_netpbm(path, &img)) goto done;
            view.data = img.data;
            view.data_len = img.len;
            view.width = img.width;
            view.height = img.height;
            view.stride_bytes = (size_t)img.width * img.channels;
            view.format = img.channels == 3 ? OGS_PIXEL_FORMAT_RGB8 : OGS_PIXEL_FORMAT_GRAY8;
            if (check(ogs_push_frame(slam, &view, t_ns, NULL, &r), "ogs_push_frame")) {
                free(img.data);
                goto done;
            }
            printf("frame %" PRIu64 " t=%" PRId64 " ns state=%u keyframe=%u\n", r.frame_id,
                   r.timestamp_ns, r.state, r.is_keyframe);
            if (soak) {
                OgsSlamStatus st;
                memset(&st, 0, sizeof st);
                st.struct_size = sizeof st;
                if (check(ogs_poll_status(slam, &st), "ogs_poll_status")) {
                    free(img.data);
                    goto done;
                }
                fprintf(soak, "%" PRIu64 ",%" PRIu64 ",%" PRIu64 ",%" PRIu64 ",%u,%.3f,%u,%u,%u\n",
                        r.frame_id, rss_bytes(), st.gaussians, st.map_bytes, st.keyframes,
                        st.tracking_ms, st.mapper_state, r.state, r.is_keyframe);
            }
            /* Bad input: the same timestamp again must be refused, leaving the state as it was. */
            if (n == 0 && ogs_push_frame(slam, &view, t_ns, NULL, NULL) == OGS_STATUS_OK) {
                fprintf(stderr, "a repeated timestamp was accepted\n");
                free(img.data);
                goto done;
            } else if (n == 0) {
                printf("repeated timestamp refused as expected: %s\n", ogs_last_error());
            }
            free(img.data);
            last_ns = t_ns;
            n++;
        }
        (void)last_ns;
        if (n == 0) {
            fprintf(stderr, "no frames in %s\n", seq);
            goto done;
        }
    }
    if (check(ogs_finish(slam), "ogs_finish")) goto done;

    /* Size query, then the copy. */
    if (ogs_get_trajectory(slam, NULL, 0, &count) != OGS_STATUS_OK && count == 0) {
        fprintf(stderr, "trajectory query failed: %s\n", ogs_last_error());
        goto done;
    }
    traj = calloc(count, sizeof *traj);
    if (!traj || check(ogs_get_trajectory(slam, traj, count, &count), "ogs_get_trajectory"))
        goto done;
    out = fopen(traj_path, "w");
    if (!out) {
        fprintf(stderr, "cannot write %s: %s\n", traj_path, strerror(errno));
        goto done;
    }
    fprintf(out, "# timestamp tx ty tz qx qy qz qw (T_wc, TUM)\n");
    for (size_t i = 0; i < count; i++) {
        const OgsFrameResult *r = &traj[i];
        fprintf(out, "%.9f %.9g %.9g %.9g %.9g %.9g %.9g %.9g\n", (double)r->timestamp_ns * 1e-9,
                r->translation_wc[0], r->translation_wc[1], r->translation_wc[2],
                r->rotation_wc.qx, r->rotation_wc.qy, r->rotation_wc.qz, r->rotation_wc.qw);
    }
    if (fclose(out)) {
        out = NULL;
        fprintf(stderr, "cannot write %s\n", traj_path);
        goto done;
    }
    out = NULL;
    printf("wrote %zu poses to %s\n", count, traj_path);

    {
        /* One render at quarter size from the latest pose: colour and depth. */
        OgsFrameResult latest;
        OgsIntrinsics k = config.camera;
        OgsRenderBuffers buffers;
        uint8_t *rgb;
        float *depth;
        size_t pixels;
        OgsStatus s;
        if (check(ogs_get_pose(slam, OGS_LATEST_FRAME, &latest), "ogs_get_pose")) goto done;
        k.width = config.camera.width / 4 ? config.camera.width / 4 : 1;
        k.height = config.camera.height / 4 ? config.camera.height / 4 : 1;
        k.fx /= 4;
        k.fy /= 4;
        k.cx = (k.cx + 0.5) / 4 - 0.5;
        k.cy = (k.cy + 0.5) / 4 - 0.5;
        pixels = (size_t)k.width * k.height;
        rgb = malloc(3 * pixels);
        depth = malloc(pixels * sizeof *depth);
        memset(&buffers, 0, sizeof buffers);
        buffers.color_rgb8 = rgb;
        buffers.color_rgb8_len = 3 * pixels;
        buffers.depth = depth;
        buffers.depth_len = pixels;
        if (!rgb || !depth) {
            free(rgb);
            free(depth);
            goto done;
        }
        s = ogs_render_view(slam, latest.t_wc, &k, &buffers);
        if (s == OGS_STATUS_INVALID_STATE) {
            /* Too few frames to have initialised a map: nothing to render yet. */
            printf("no render: %s\n", ogs_last_error());
        } else if (check(s, "ogs_render_view")) {
            free(rgb);
            free(depth);
            goto done;
        } else {
            printf("rendered %ux%u from frame %" PRIu64 "\n", k.width, k.height, latest.frame_id);
        }
        free(rgb);
        free(depth);
    }
    {
        OgsSlamStatus status;
        status.struct_size = sizeof status;
        if (check(ogs_poll_status(slam, &status), "ogs_poll_status")) goto done;
        printf("status: %" PRIu64 " frames, %" PRIu64 " rejected, %u keyframes, %" PRIu64
               " gaussians\n",
               status.frames, status.rejected_frames, status.keyframes, status.gaussians);
    }
    if (map_path) {
        OgsStatus e = ogs_export_map(slam, map_path);
        if (e == OGS_STATUS_INVALID_STATE) {
            printf("no map exported: %s\n", ogs_last_error());
        } else if (check(e, "ogs_export_map")) {
            goto done;
        }
    }
    rc = 0;

done:
    if (out) fclose(out);
    if (soak && fclose(soak)) rc = 1;
    if (times) fclose(times);
    free(traj);
    free(first.data);
    ogs_destroy(slam);
    /* Stop forwarding before the process tears down. */
    ogs_set_log_callback(NULL, NULL, OGS_LOG_LEVEL_OFF);
    return rc;
}
