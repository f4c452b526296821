// Compiles the C header as C++ (extern "C" linkage, no C-only constructs) and checks the
// layout facts the C API documents.
#include "opengs_slam.h"

#include <cstddef>
#include <cstdio>
#include <cstring>
#include <type_traits>

static_assert(offsetof(OgsConfig, struct_size) == 0, "struct_size must come first");
static_assert(offsetof(OgsSlamStatus, struct_size) == 0, "struct_size must come first");
static_assert(sizeof(OgsFrameResult) % 8 == 0, "OgsFrameResult keeps 8-byte multiples");
static_assert(std::is_standard_layout<OgsConfig>::value, "OgsConfig is plain data");
static_assert(sizeof(OgsQuaternion) == 4 * sizeof(double), "qw qx qy qz");

int main() {
    OgsConfig config;
    std::memset(&config, 0, sizeof config);
    config.struct_size = sizeof config;
    if (ogs_config_default(&config) != OGS_STATUS_OK) {
        std::fprintf(stderr, "ogs_config_default: %s\n", ogs_last_error());
        return 1;
    }
    OgsSlam *slam = nullptr;
    config.preset = OGS_PRESET_CI;
    config.camera.width = 0;  // refused, naming the field
    if (ogs_create(&config, &slam) == OGS_STATUS_OK || slam != nullptr) {
        std::fprintf(stderr, "a zero-width camera was accepted\n");
        return 1;
    }
    std::printf("C++ unit: opengs-slam %s, expected refusal: %s\n", ogs_version(),
                ogs_last_error());
    return 0;
}
