// A ROS-node-shaped consumer of the LMSC C API, without ROS: a PointCloud2 callback that completes the
// scene at the finest scale that fits a deadline and "publishes" the occupied voxel centres.
//
// In a real ROS 2 node, `sensor_msgs::PointCloud2` below is the generated message type, `on_cloud` is
// the subscription callback and `publish` fills a PointCloud2 or MarkerArray; the LMSC calls stay the
// same. The message borrowing and the scale choice come from lmsc_node.hpp, which ros/lmsc_node uses too.
// Build (see the README): lib=$(bash scripts/target_dir.sh release); g++ -std=c++17 -I capi/include
//   capi/examples/cpp/lmsc_node.cpp -L "$lib" -llmsc -Wl,-rpath,"$lib"
//
// Usage: lmsc_node MODELS_DIR SCAN.bin DEADLINE_MS FRAMES [LABELS_OUT]
//   SCAN.bin is a KITTI velodyne scan (float32 x, y, z, intensity), laid out here as a Velodyne-driver
//   PointCloud2 with padding; the last frame's label grid is written raw to LABELS_OUT.

#include "lmsc.h"
#include "lmsc_node.hpp"

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <map>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace sensor_msgs {
// The fields of sensor_msgs/msg/PointField and PointCloud2 that matter here.
struct PointField {
  static constexpr uint8_t FLOAT32 = 7;
  static constexpr uint8_t UINT16 = 4;
  std::string name;
  uint32_t offset;
  uint8_t datatype;
  uint32_t count;
};
struct PointCloud2 {
  uint32_t height = 1, width = 0;
  std::vector<PointField> fields;
  bool is_bigendian = false;
  uint32_t point_step = 0, row_step = 0;
  std::vector<uint8_t> data;
  bool is_dense = false;
};
}  // namespace sensor_msgs

namespace {

// Throws with lmsc's own message when a call fails.
void check(int32_t code, const char* what) {
  if (code != LMSC_OK) {
    throw std::runtime_error(std::string(what) + " failed (" + std::to_string(code) +
                             "): " + lmsc_last_error());
  }
}

class SceneCompletionNode {
 public:
  SceneCompletionNode(const std::string& models_dir, double deadline_ms) {
    if (lmsc_abi_version() != LMSC_ABI_VERSION) {
      throw std::runtime_error("liblmsc does not match lmsc.h");
    }
    LmscEngineOptions options = lmsc_engine_options_default();
    options.threads = 2;
    LmscEngine* raw = nullptr;
    check(lmsc_engine_open(models_dir.c_str(), &options, &raw), "lmsc_engine_open");
    engine_.reset(raw);  // owned from here on: a throw below frees it
    uint32_t scales_mask = 0;
    check(lmsc_engine_scales(engine_.get(), &scales_mask), "lmsc_engine_scales");
    uint32_t n = 0;
    check(lmsc_engine_num_classes(engine_.get(), &n), "lmsc_engine_num_classes");
    classes_.resize(n);
    for (uint32_t c = 0; c < n; ++c)
      check(lmsc_engine_class(engine_.get(), c, &classes_[c]), "lmsc_engine_class");
    // A graph's first run is cold (about twice a warm one at 1:1): pay it now, not on the first scan.
    check(lmsc_engine_warm_up(engine_.get(), nullptr), "lmsc_engine_warm_up");
    // Starts coarse (1:8 is the cheapest graph) and moves finer while the deadline allows.
    scale_.emplace(scales_mask, deadline_ms);
  }

  // The subscription callback.
  void on_cloud(const sensor_msgs::PointCloud2& msg) {
    std::vector<LmscPointField> fields;
    const LmscPointCloud2 cloud = lmsc::borrow_cloud(msg, fields);  // the data borrowed, not copied

    const uint32_t scale = scale_->next();
    auto t0 = std::chrono::steady_clock::now();
    LmscCompletion* out = nullptr;
    // NULL pose: the LiDAR sits like KITTI's HDL-64E; pass 16 doubles (sensor -> grid) otherwise.
    check(lmsc_complete_points(engine_.get(), &cloud, nullptr, scale, &out), "lmsc_complete_points");
    double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    publish(*out, ms);
    lmsc_completion_free(out);
    scale_->record(scale, ms);
  }

  const std::vector<uint8_t>& last_labels() const { return last_labels_; }

 private:
  // Where a node would publish: here the centres are summarised per class and the labels kept.
  void publish(const LmscCompletion& c, double ms) {
    std::map<uint8_t, size_t> per_class;
    for (size_t i = 0; i < c.num_centres; ++i) per_class[c.centres[i].class_id]++;
    std::printf("frame %zu: scale 1:%u grid %ux%ux%u voxel %.1f m, %zu of %zu points kept, %zu voxel centres, %.1f ms\n",
                frame_++, c.scale, c.dims[0], c.dims[1], c.dims[2], c.voxel_size, c.points_kept, c.points_in,
                c.num_centres, ms);
    for (const auto& [cls, n] : per_class) {
      const LmscClass& k = classes_.at(cls);
      std::printf("  %-14s (SemanticKITTI %3u, rgb %3u %3u %3u): %zu\n", k.name, k.semantic_kitti_id, k.color[0],
                  k.color[1], k.color[2], n);
    }
    if (c.num_centres > 0) {
      const LmscVoxelCentre& v = c.centres[0];
      std::printf("  first centre %.3f %.3f %.3f class %u\n", v.x, v.y, v.z, v.class_id);
    }
    last_labels_.assign(c.labels, c.labels + c.num_labels);
  }

  lmsc::EngineHandle engine_;
  std::optional<lmsc::AnytimeScale> scale_;  // made once the engine says which scales it offers
  std::vector<LmscClass> classes_;
  std::vector<uint8_t> last_labels_;
  size_t frame_ = 0;
};

// A KITTI .bin scan as a Velodyne-driver PointCloud2: x y z float32, 4 bytes padding, intensity
// float32, ring uint16, 32-byte points.
sensor_msgs::PointCloud2 read_scan(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error("cannot open " + path);
  std::vector<char> raw((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (raw.size() % 16 != 0) throw std::runtime_error(path + " is not a KITTI scan (size % 16 != 0)");
  const size_t n = raw.size() / 16;
  sensor_msgs::PointCloud2 msg;
  using F = sensor_msgs::PointField;
  msg.fields = {{"x", 0, F::FLOAT32, 1}, {"y", 4, F::FLOAT32, 1}, {"z", 8, F::FLOAT32, 1},
                {"intensity", 16, F::FLOAT32, 1}, {"ring", 20, F::UINT16, 1}};
  msg.point_step = 32;
  msg.width = static_cast<uint32_t>(n);
  msg.row_step = msg.width * msg.point_step;
  msg.data.assign(static_cast<size_t>(msg.row_step), 0);
  for (size_t i = 0; i < n; ++i) {
    uint8_t* p = msg.data.data() + i * msg.point_step;
    std::memcpy(p, raw.data() + i * 16, 12);           // x, y, z
    std::memcpy(p + 16, raw.data() + i * 16 + 12, 4);  // intensity
    const uint16_t ring = static_cast<uint16_t>(i % 64);
    std::memcpy(p + 20, &ring, 2);
  }
  return msg;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 5) {
    std::fprintf(stderr, "usage: %s MODELS_DIR SCAN.bin DEADLINE_MS FRAMES [LABELS_OUT]\n", argv[0]);
    return 2;
  }
  try {
    std::printf("lmsc %s (ABI %u)\n", lmsc_version(), lmsc_abi_version());
    SceneCompletionNode node(argv[1], std::stod(argv[3]));
    const sensor_msgs::PointCloud2 msg = read_scan(argv[2]);
    const int frames = std::stoi(argv[4]);
    for (int i = 0; i < frames; ++i) node.on_cloud(msg);
    if (argc > 5) {
      std::ofstream out(argv[5], std::ios::binary);
      out.write(reinterpret_cast<const char*>(node.last_labels().data()),
                static_cast<std::streamsize>(node.last_labels().size()));
      if (!out) throw std::runtime_error(std::string("cannot write ") + argv[5]);
    }
    // A hostile message is an error code and a message, not a crash.
    sensor_msgs::PointCloud2 bad = msg;
    bad.row_step -= 1;
    try {
      node.on_cloud(bad);
      std::printf("hostile message: accepted?!\n");
      return 1;
    } catch (const std::exception& e) {
      std::printf("hostile message rejected: %s\n", e.what());
    }
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
  return 0;
}
