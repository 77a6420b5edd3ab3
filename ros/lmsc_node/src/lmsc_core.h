// ROS-free core of lmsc_node: owns an LMSC engine, completes a PointCloud2 (borrowed as LmscPointCloud2)
// at a fixed scale or at the finest scale that fits a per-scan deadline, and turns the result into the
// bytes the node publishes (the voxels, and the 2D occupancy grid). A ROS 1 or ROS 2 wrapper only copies
// message fields in and out.
#pragma once

#include "lmsc.h"
#include "lmsc_node.hpp"

#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace lmsc {

struct CoreOptions {
  std::string models_dir;
  std::string ort_library;         // empty: search (ORT_DYLIB_PATH, then the usual places)
  uint32_t threads = 2;            // intra-op threads; 0 lets ONNX Runtime choose
  uint32_t scale = 4;              // fixed scale (1, 2, 4, 8); ignored when deadline_ms > 0
  double deadline_ms = 0;          // > 0: anytime mode, the finest scale whose latency fits
  bool observed = true;            // the observed-voxel rule: no voxel the scan hit is labelled empty
  uint32_t gate = LMSC_GATE_AUTO;  // the gated 1:1 head: LMSC_GATE_OFF, _ON or _AUTO (on where measured faster)
  bool has_pose = false;           // false: the sensor sits like KITTI's HDL-64E
  std::array<double, 16> sensor_to_grid{};  // row-major rigid 4x4, sensor frame -> grid frame
  // The 2D occupancy grid (lmsc_occupancy_grid; the rule is at LmscOccupancyOptions in lmsc.h). Unset
  // fields keep the library's defaults.
  bool occupancy = true;
  std::optional<std::vector<uint8_t>> obstacle_classes, ground_classes;
  std::optional<float> band_min, band_max, nominal_ground_z;
};

// A completion's 2D occupancy grid, laid out as nav_msgs/OccupancyGrid.
struct Occupancy {
  uint32_t width = 0, height = 0;
  float resolution = 0;
  // Pose of cell (0, 0)'s outer corner in the cloud's frame: the grid frame's origin mapped back through
  // the inverse of the pose the scan was completed with (identity rotation without one).
  std::array<double, 3> position{};
  std::array<double, 4> orientation{0, 0, 0, 1};  // quaternion x, y, z, w
  std::vector<int8_t> data;  // 0 free, 100 occupied, -1 unknown; row 0 is the lowest y
};

// One PointField of the output cloud, as ROS spells it.
struct OutField {
  const char* name;
  uint32_t offset;
  uint8_t datatype;
};

// The completed scene, ready to publish.
struct Result {
  uint32_t scale = 0;
  double latency_ms = 0;
  float voxel_size = 0;
  size_t points_in = 0, points_kept = 0;
  // One record per non-empty voxel: x, y, z float32, class uint8 (+3 pad), rgb float32 (packed).
  std::vector<uint8_t> cloud;
  size_t num_points = 0;
  // Centres per class (x, y, z triples), for a CUBE_LIST each.
  std::map<uint8_t, std::vector<std::array<float, 3>>> per_class;
  std::optional<Occupancy> occupancy;  // when CoreOptions::occupancy
};

// The output cloud's point_step (x, y, z, class, 3 pad bytes, rgb).
constexpr uint32_t kOutPointStep = 20;
const std::vector<OutField>& out_fields();

class Core {
 public:
  explicit Core(const CoreOptions& opts);
  Core(const Core&) = delete;
  Core& operator=(const Core&) = delete;

  // Completes one cloud; `sensor_to_grid` (16 row-major doubles, e.g. from tf2) overrides the options'
  // pose for this scan. Throws std::invalid_argument for a message the library rejects (bad layout, no
  // finite point in range) and std::runtime_error for other failures.
  Result complete(const LmscPointCloud2& cloud, const double* sensor_to_grid = nullptr);

  const LmscClass& cls(uint8_t id) const { return classes_.at(id); }
  size_t num_classes() const { return classes_.size(); }
  uint32_t next_scale() const { return anytime_ ? anytime_->next() : opts_.scale; }
  // The start-up run of every loaded scale on a full grid (lmsc_engine_warm_up), slowest scale, ms: the
  // first real scan is then not the cold one.
  double warm_up_ms() const { return warm_up_ms_; }

 private:
  CoreOptions opts_;
  EngineHandle engine_;
  std::optional<AnytimeScale> anytime_;  // deadline mode only (lmsc_node.hpp, shared with the C++ example)
  std::vector<LmscClass> classes_;
  LmscOccupancyOptions occupancy_;            // points into the two lists below
  std::vector<uint8_t> obstacles_, ground_;
  double warm_up_ms_ = 0;
};

}  // namespace lmsc
