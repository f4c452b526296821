/* Layout of the daemon's iceoryx2 wire types as C sees them (include/opengs_ipc.h): the same
 * sizes and offsets as src/ipc/messages.rs asserts in Rust (wire_layouts_are_fixed). A mismatch
 * fails compilation. Built by scripts/ipc_check.sh. */
#include <assert.h>
#include <stddef.h>
#include <string.h>

#include "opengs_ipc.h"

static_assert(sizeof(FrameHeader) == 40, "FrameHeader size");
static_assert(_Alignof(FrameHeader) == 8, "FrameHeader alignment");
static_assert(offsetof(FrameHeader, sequence) == 0, "FrameHeader.sequence");
static_assert(offsetof(FrameHeader, capture_timestamp_ns) == 8, "FrameHeader.capture_timestamp_ns");
static_assert(offsetof(FrameHeader, width) == 16, "FrameHeader.width");
static_assert(offsetof(FrameHeader, height) == 20, "FrameHeader.height");
static_assert(offsetof(FrameHeader, stride_bytes) == 24, "FrameHeader.stride_bytes");
static_assert(offsetof(FrameHeader, pixel_format) == 28, "FrameHeader.pixel_format");
static_assert(offsetof(FrameHeader, camera_id) == 32, "FrameHeader.camera_id");

static_assert(sizeof(PoseMessage) == 96, "PoseMessage size");
static_assert(offsetof(PoseMessage, tx) == 16, "PoseMessage.tx");
static_assert(offsetof(PoseMessage, qw) == 40, "PoseMessage.qw");
static_assert(offsetof(PoseMessage, qz) == 64, "PoseMessage.qz");
static_assert(offsetof(PoseMessage, tracking_state) == 72, "PoseMessage.tracking_state");
static_assert(offsetof(PoseMessage, is_keyframe) == 76, "PoseMessage.is_keyframe");
static_assert(offsetof(PoseMessage, map_gaussians) == 80, "PoseMessage.map_gaussians");
static_assert(offsetof(PoseMessage, frame_id) == 88, "PoseMessage.frame_id");

static_assert(sizeof(ControlRequest) == 336, "ControlRequest size");
static_assert(offsetof(ControlRequest, path) == 8, "ControlRequest.path");
static_assert(offsetof(ControlRequest, use_pose) == 264, "ControlRequest.use_pose");
static_assert(offsetof(ControlRequest, t_wc) == 280, "ControlRequest.t_wc");

static_assert(sizeof(DaemonStats) == 152, "DaemonStats size");
static_assert(offsetof(DaemonStats, last_tracking_us) == 128, "DaemonStats.last_tracking_us");
static_assert(offsetof(DaemonStats, mapper_state) == 144, "DaemonStats.mapper_state");
static_assert(sizeof(ControlResponse) == 424, "ControlResponse size");
static_assert(offsetof(ControlResponse, stats) == 8, "ControlResponse.stats");
static_assert(offsetof(ControlResponse, message_len) == 160, "ControlResponse.message_len");
static_assert(offsetof(ControlResponse, message) == 168, "ControlResponse.message");

static_assert(PIXEL_FORMAT_GRAY8 == 1 && PIXEL_FORMAT_RGB8 == 2, "pixel format codes");
static_assert(PIXEL_FORMAT_BGR8 == 3 && PIXEL_FORMAT_RGBA8 == 4, "pixel format codes");
static_assert(CONTROL_TEXT_CAPACITY == 256, "control text capacity");

int main(void) {
    /* The type names a C++ port must declare as IOX2_TYPE_NAME. */
    return strcmp(FRAME_HEADER_TYPE_NAME, "opengs::ipc::FrameHeader") != 0 ||
           strcmp(POSE_MESSAGE_TYPE_NAME, "opengs::ipc::PoseMessage") != 0;
}
