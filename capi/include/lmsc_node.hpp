// C++17 helpers for a node built on the LMSC C API: header-only, and free of ROS so that both the
// standalone example (capi/examples/cpp/lmsc_node.cpp) and the ROS node (ros/lmsc_node, whose core a
// ROS 2 wrapper would share) use the same code for the two things every such node does: borrowing a
// PointCloud2 for lmsc_complete_points, and the anytime choice of scale under a per-scan deadline.
#pragma once

#include "lmsc.h"

#include <cstdint>
#include <map>
#include <memory>
#include <stdexcept>
#include <vector>

namespace lmsc {

// Owns an engine from lmsc_engine_open, so that a constructor which throws after opening it (a missing
// scale, a class-table error) still frees it: open into a raw pointer, then `handle.reset(raw)` at once.
struct EngineFree {
  void operator()(LmscEngine* engine) const { lmsc_engine_free(engine); }
};
using EngineHandle = std::unique_ptr<LmscEngine, EngineFree>;

// Borrows `msg` (sensor_msgs/PointCloud2 of ROS 1 or ROS 2, or any struct with the same member names)
// as the LmscPointCloud2 that lmsc_complete_points reads, without copying its data. `fields` receives
// the field descriptors; it and `msg` must outlive the returned view.
template <class PointCloud2>
LmscPointCloud2 borrow_cloud(const PointCloud2& msg, std::vector<LmscPointField>& fields) {
  fields.clear();
  fields.reserve(msg.fields.size());
  for (const auto& f : msg.fields) fields.push_back({f.name.c_str(), f.offset, f.datatype, f.count});
  LmscPointCloud2 cloud{};
  cloud.fields = fields.data();
  cloud.num_fields = fields.size();
  cloud.point_step = msg.point_step;
  cloud.row_step = msg.row_step;
  cloud.width = msg.width;
  cloud.height = msg.height;
  cloud.is_bigendian = msg.is_bigendian;
  cloud.is_dense = msg.is_dense;
  cloud.data = msg.data.data();
  cloud.data_len = msg.data.size();
  return cloud;
}

// True for the scales LMSC has: 1, 2, 4 and 8 (1:1 .. 1:8).
inline bool is_scale(uint32_t scale) { return scale == 1 || scale == 2 || scale == 4 || scale == 8; }

// True when `scales_mask` (lmsc_engine_scales' bits, in which scale 1:s is the bit of value s) offers
// `scale`.
inline bool offers(uint32_t scales_mask, uint32_t scale) { return is_scale(scale) && (scales_mask & scale) != 0; }

// The anytime scale for a stream of scans under a per-scan deadline: start at the coarsest scale offered (1:8 is an early exit of the network, the cheapest graph); after
// each scan go one offered scale coarser if it missed the deadline, else one finer if that graph's last
// measured latency, or 3x this scan's when it has not run yet (a finer graph costs a few times more),
// fits the deadline. Latency varies from scan to scan, so the choice follows what was measured. What a
// scale last measured fades by kFade for every scan run at another scale, so a cold first run or one slow
// scan does not bar it for good (lmsc_runtime::anytime, the same rule).
class AnytimeScale {
 public:
  AnytimeScale(uint32_t scales_mask, double deadline_ms) : mask_(scales_mask), deadline_ms_(deadline_ms) {
    for (uint32_t s = 8; s >= 1 && !scale_; s /= 2)
      if (offers(mask_, s)) scale_ = s;
    if (!scale_) throw std::runtime_error("the engine offers no scale");
  }

  // The scale to run the next scan at.
  uint32_t next() const { return scale_; }

  // Records that a scan at `scale` took `ms` and picks the next scan's scale.
  void record(uint32_t scale, double ms) {
    for (auto& [s, l] : latency_ms_)
      if (s != scale) l *= kFade;
    latency_ms_[scale] = ms;
    if (ms > deadline_ms_) {
      for (uint32_t s = scale * 2; s <= 8; s *= 2)
        if (offers(mask_, s)) {
          scale_ = s;
          return;
        }
      return;
    }
    uint32_t finer = scale / 2;
    while (finer >= 1 && !offers(mask_, finer)) finer /= 2;
    if (finer == 0) return;
    const auto known = latency_ms_.find(finer);
    const double estimate = known != latency_ms_.end() ? known->second : 3.0 * ms;
    if (estimate <= deadline_ms_) scale_ = finer;
  }

 private:
  static constexpr double kFade = 0.98;
  uint32_t mask_;
  double deadline_ms_;
  uint32_t scale_ = 0;
  std::map<uint32_t, double> latency_ms_;
};

}  // namespace lmsc
