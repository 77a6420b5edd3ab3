// lmsc_reference: lmsc::Core on KITTI velodyne scans without ROS. For each SCAN.bin it writes
// OUT_DIR/SCAN.voxels, the bytes lmsc_node publishes as its voxels cloud's data for that scan at SCALE.
//
// Usage: lmsc_reference MODELS_DIR SCALE OUT_DIR SCAN.bin...
// LMSC_POSE="16 numbers" (row-major sensor-to-grid 4x4) sets the pose, as lmsc_node's ~sensor_to_grid.

#include "lmsc_core.h"

#include <cstdio>
#include <cstdlib>
#include <sstream>
#include <cstring>
#include <fstream>
#include <iterator>

namespace {

std::vector<uint8_t> read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error("cannot open " + path);
  return std::vector<uint8_t>((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 5) {
    std::fprintf(stderr, "usage: %s MODELS_DIR SCALE OUT_DIR SCAN.bin...\n", argv[0]);
    return 2;
  }
  try {
    lmsc::CoreOptions o;
    o.models_dir = argv[1];
    o.scale = static_cast<uint32_t>(std::stoul(argv[2]));
    if (const char* pose = std::getenv("LMSC_POSE")) {
      std::istringstream in(pose);
      for (double& v : o.sensor_to_grid)
        if (!(in >> v)) throw std::invalid_argument("LMSC_POSE must hold 16 numbers");
      o.has_pose = true;
    }
    lmsc::Core core(o);
    const LmscPointField fields[] = {{"x", 0, LMSC_FLOAT32, 1}, {"y", 4, LMSC_FLOAT32, 1},
                                     {"z", 8, LMSC_FLOAT32, 1}, {"intensity", 12, LMSC_FLOAT32, 1}};
    for (int i = 4; i < argc; ++i) {
      const std::string path = argv[i];
      const std::vector<uint8_t> raw = read_file(path);
      if (raw.size() % 16) throw std::runtime_error(path + " is not a KITTI scan");
      LmscPointCloud2 cloud{};
      cloud.fields = fields;
      cloud.num_fields = 4;
      cloud.point_step = 16;
      cloud.width = static_cast<uint32_t>(raw.size() / 16);
      cloud.height = 1;
      cloud.row_step = cloud.point_step * cloud.width;
      cloud.data = raw.data();
      cloud.data_len = raw.size();
      const lmsc::Result r = core.complete(cloud);
      std::string base = path.substr(path.find_last_of('/') + 1);
      base = base.substr(0, base.find('.'));
      const std::string out = std::string(argv[3]) + "/" + base + ".voxels";
      std::ofstream f(out, std::ios::binary);
      f.write(reinterpret_cast<const char*>(r.cloud.data()), static_cast<std::streamsize>(r.cloud.size()));
      if (!f) throw std::runtime_error("cannot write " + out);
      std::printf("%s: scale 1:%u, %zu of %zu points kept, %zu voxels, %.1f ms\n", base.c_str(), r.scale,
                  r.points_kept, r.points_in, r.num_points, r.latency_ms);
    }
  } catch (const std::exception& e) {
    std::fprintf(stderr, "lmsc_reference: %s\n", e.what());
    return 1;
  }
  return 0;
}
