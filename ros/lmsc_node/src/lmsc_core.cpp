#include "lmsc_core.h"

#include <chrono>
#include <cmath>
#include <cstring>

namespace lmsc {
namespace {

void check(int32_t code, const char* what) {
  if (code == LMSC_OK) return;
  std::string msg = std::string(what) + " failed (" + std::to_string(code) + "): " + lmsc_last_error();
  if (code == LMSC_ERROR_INVALID_ARGUMENT || code == LMSC_ERROR_NULL_ARGUMENT) throw std::invalid_argument(msg);
  throw std::runtime_error(msg);
}

// PCL's packed rgb: 0x00RRGGBB reinterpreted as float32.
float pack_rgb(const uint8_t c[3]) {
  const uint32_t v = (uint32_t(c[0]) << 16) | (uint32_t(c[1]) << 8) | uint32_t(c[2]);
  float f;
  std::memcpy(&f, &v, 4);
  return f;
}

struct CompletionGuard {
  LmscCompletion* p = nullptr;
  ~CompletionGuard() { lmsc_completion_free(p); }
};

struct GridGuard {
  LmscOccupancyGrid* p = nullptr;
  ~GridGuard() { lmsc_occupancy_grid_free(p); }
};

// The grid of `c` with its origin in the cloud's frame: `pose` (16 row-major doubles, sensor -> grid, or
// NULL for identity) inverted, p_sensor = R^T (p_grid - t), the grid's axes R^T as a quaternion.
Occupancy occupancy_of(const LmscCompletion& c, const LmscOccupancyOptions& o, const double* pose) {
  GridGuard g;
  check(lmsc_occupancy_grid(&c, &o, &g.p), "lmsc_occupancy_grid");
  Occupancy out;
  out.width = g.p->width;
  out.height = g.p->height;
  out.resolution = g.p->resolution;
  out.data.assign(g.p->data, g.p->data + g.p->num_cells);
  const double p[3] = {g.p->origin[0], g.p->origin[1], g.p->origin[2]};
  if (!pose) {
    out.position = {p[0], p[1], p[2]};
    return out;
  }
  auto r = [pose](int i, int j) { return pose[i * 4 + j]; };  // R of sensor -> grid
  double d[3];
  for (int i = 0; i < 3; ++i) d[i] = p[i] - pose[i * 4 + 3];
  for (int i = 0; i < 3; ++i) out.position[i] = r(0, i) * d[0] + r(1, i) * d[1] + r(2, i) * d[2];
  // m = R^T, then the usual trace-based conversion (largest-diagonal branch for accuracy).
  auto m = [&](int i, int j) { return r(j, i); };
  const double tr = m(0, 0) + m(1, 1) + m(2, 2);
  double x, y, z, w;
  if (tr > 0) {
    const double s = 2 * std::sqrt(tr + 1);
    w = s / 4, x = (m(2, 1) - m(1, 2)) / s, y = (m(0, 2) - m(2, 0)) / s, z = (m(1, 0) - m(0, 1)) / s;
  } else if (m(0, 0) > m(1, 1) && m(0, 0) > m(2, 2)) {
    const double s = 2 * std::sqrt(1 + m(0, 0) - m(1, 1) - m(2, 2));
    w = (m(2, 1) - m(1, 2)) / s, x = s / 4, y = (m(0, 1) + m(1, 0)) / s, z = (m(0, 2) + m(2, 0)) / s;
  } else if (m(1, 1) > m(2, 2)) {
    const double s = 2 * std::sqrt(1 + m(1, 1) - m(0, 0) - m(2, 2));
    w = (m(0, 2) - m(2, 0)) / s, x = (m(0, 1) + m(1, 0)) / s, y = s / 4, z = (m(1, 2) + m(2, 1)) / s;
  } else {
    const double s = 2 * std::sqrt(1 + m(2, 2) - m(0, 0) - m(1, 1));
    w = (m(1, 0) - m(0, 1)) / s, x = (m(0, 2) + m(2, 0)) / s, y = (m(1, 2) + m(2, 1)) / s, z = s / 4;
  }
  out.orientation = {x, y, z, w};
  return out;
}

}  // namespace

const std::vector<OutField>& out_fields() {
  static const std::vector<OutField> f = {
      {"x", 0, LMSC_FLOAT32}, {"y", 4, LMSC_FLOAT32}, {"z", 8, LMSC_FLOAT32},
      {"class", 12, LMSC_UINT8}, {"rgb", 16, LMSC_FLOAT32}};
  return f;
}

Core::Core(const CoreOptions& opts) : opts_(opts) {
  if (lmsc_abi_version() != LMSC_ABI_VERSION) throw std::runtime_error("liblmsc does not match lmsc.h");
  LmscEngineOptions o = lmsc_engine_options_default();
  o.threads = opts.threads;
  o.observed = opts.observed ? 1 : 0;
  o.gate = opts.gate;
  if (opts.deadline_ms <= 0) {
    if (!is_scale(opts.scale))
      throw std::invalid_argument("scale must be 1, 2, 4 or 8, not " + std::to_string(opts.scale));
    o.scales_mask = opts.scale;  // load only the graph it will run (the mask bit of 1:s has the value s)
  }
  if (!opts.ort_library.empty()) o.ort_library = opts_.ort_library.c_str();
  LmscEngine* raw = nullptr;
  check(lmsc_engine_open(opts.models_dir.c_str(), &o, &raw), "lmsc_engine_open");
  engine_.reset(raw);  // owned from here on: a throw below frees it
  uint32_t scales_mask = 0;
  check(lmsc_engine_scales(engine_.get(), &scales_mask), "lmsc_engine_scales");
  uint32_t n = 0;
  check(lmsc_engine_num_classes(engine_.get(), &n), "lmsc_engine_num_classes");
  classes_.resize(n);
  for (uint32_t c = 0; c < n; ++c) check(lmsc_engine_class(engine_.get(), c, &classes_[c]), "lmsc_engine_class");
  if (opts.deadline_ms > 0) {
    anytime_.emplace(scales_mask, opts.deadline_ms);  // starts at the coarsest (cheapest) graph
  } else if (!offers(scales_mask, opts.scale)) {
    throw std::runtime_error("the models lack scale 1:" + std::to_string(opts.scale));
  }
  occupancy_ = lmsc_occupancy_options_default();
  if (opts.obstacle_classes) {
    obstacles_ = *opts.obstacle_classes;
    occupancy_.obstacle_classes = obstacles_.empty() ? nullptr : obstacles_.data();
    occupancy_.num_obstacle_classes = obstacles_.size();
  }
  if (opts.ground_classes) {
    ground_ = *opts.ground_classes;
    occupancy_.ground_classes = ground_.empty() ? nullptr : ground_.data();
    occupancy_.num_ground_classes = ground_.size();
  }
  if (opts.band_min) occupancy_.band_min = *opts.band_min;
  if (opts.band_max) occupancy_.band_max = *opts.band_max;
  if (opts.nominal_ground_z) occupancy_.nominal_ground_z = *opts.nominal_ground_z;
  if (opts.occupancy) {
    // Options the library refuses (class 0, a class in both lists, an empty band) fail here, at start-up,
    // not on every scan: project a one-voxel completion once.
    const uint8_t empty = 0;
    LmscCompletion probe{};
    probe.scale = 1;
    probe.dims[0] = probe.dims[1] = probe.dims[2] = 1;
    probe.voxel_size = 0.2f;
    probe.labels = &empty;
    probe.num_labels = 1;
    GridGuard g;
    if (lmsc_occupancy_grid(&probe, &occupancy_, &g.p) != LMSC_OK)
      throw std::invalid_argument(std::string("occupancy options: ") + lmsc_last_error());
  }
  // Last, once every option is known good: a graph's first run is cold (about twice a warm one at
  // 1:1), so pay it here, not on the first scan.
  check(lmsc_engine_warm_up(engine_.get(), &warm_up_ms_), "lmsc_engine_warm_up");
}

Result Core::complete(const LmscPointCloud2& cloud, const double* sensor_to_grid) {
  const uint32_t scale = next_scale();
  const auto t0 = std::chrono::steady_clock::now();
  CompletionGuard g;
  const double* pose = sensor_to_grid ? sensor_to_grid : opts_.has_pose ? opts_.sensor_to_grid.data() : nullptr;
  check(lmsc_complete_points(engine_.get(), &cloud, pose, scale, &g.p), "lmsc_complete_points");
  const LmscCompletion& c = *g.p;
  if (c.points_kept == 0) {
    throw std::invalid_argument("no finite point in range (" + std::to_string(c.points_in) +
                                " points in the cloud); nothing published");
  }
  Result r;
  r.scale = c.scale;
  r.voxel_size = c.voxel_size;
  r.points_in = c.points_in;
  r.points_kept = c.points_kept;
  r.num_points = c.num_centres;
  r.cloud.assign(c.num_centres * kOutPointStep, 0);
  for (size_t i = 0; i < c.num_centres; ++i) {
    const LmscVoxelCentre& v = c.centres[i];
    if (v.class_id >= classes_.size()) throw std::runtime_error("class id out of the class table");
    uint8_t* p = r.cloud.data() + i * kOutPointStep;
    std::memcpy(p + 0, &v.x, 4);
    std::memcpy(p + 4, &v.y, 4);
    std::memcpy(p + 8, &v.z, 4);
    p[12] = v.class_id;
    const float rgb = pack_rgb(classes_[v.class_id].color);
    std::memcpy(p + 16, &rgb, 4);
    r.per_class[v.class_id].push_back({v.x, v.y, v.z});
  }
  if (opts_.occupancy) r.occupancy = occupancy_of(c, occupancy_, pose);
  r.latency_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  if (anytime_) anytime_->record(scale, r.latency_ms);
  return r;
}

}  // namespace lmsc
