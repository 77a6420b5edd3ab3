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
  r.latency_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  if (anytime_) anytime_->record(scale, r.latency_ms);
  return r;
}

}  // namespace lmsc
