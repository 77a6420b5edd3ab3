// lmsc_node for ROS 1 (roscpp): a thin wrapper around lmsc::Core.
//
// Subscribes:  ~input (sensor_msgs/PointCloud2; remap it to the LiDAR topic)
// Publishes, stamped with the input header:
//   ~voxels  (sensor_msgs/PointCloud2: x, y, z float32 voxel centres, class uint8, rgb packed float32)
//   ~markers (visualization_msgs/MarkerArray: one CUBE_LIST per class)
//   ~status  (std_msgs/String: "seq=.. stamp=.. scale=.. latency_ms=.. points_in=.. points_kept=.. voxels=.. dropped=..
//     rejected=.. pose=tf|param|param_tf_failed tf_failed=.."; param_tf_failed: ~grid_frame is set but tf2
//     had no transform, so ~sensor_to_grid placed the scan)
//   ~occupancy (nav_msgs/OccupancyGrid: the completion projected to 2D, 0 free, 100 occupied, -1 unknown;
//     its origin is the grid's corner in the scan's frame; lmsc_occupancy_grid in lmsc.h has the rule)
// Parameters: ~models_dir, ~ort_library, ~threads (2), ~scale (4), ~deadline_ms (0: fixed scale),
//   ~observed (true: no voxel the scan hit is labelled empty; false: the graph's own arg-max), ~gate (auto:
//   the gated 1:1 head where measured faster; on; off: every voxel computed),
//   ~sensor_to_grid (16 doubles, row-major; absent: mounted like KITTI's HDL-64E), ~grid_frame (when set
//   and tf2 has grid_frame <- the scan's frame at its stamp, that transform is the pose; else the above),
//   ~occupancy (true), ~obstacle_classes and ~ground_classes (lists of class ids), ~band_min and ~band_max
//   (metres above the ground level), ~nominal_ground_z (grid-frame ground height where a column shows
//   none); unset ones keep the library's defaults (lmsc_occupancy_options_default).
//
// Scans are completed on a worker thread from a one-slot mailbox: a scan arriving while the previous one
// is still being completed replaces the waiting one, and the replaced scan counts as dropped.
// roscpp does not register again with a restarted master, so a 1 Hz timer watches the master's /run_id
// (new at every roscore start) and re-creates the subscription and publishers when it changes.

#include "lmsc_core.h"

#include <ros/ros.h>
#include <tf2_ros/buffer.h>
#include <tf2_ros/transform_listener.h>
#include <nav_msgs/OccupancyGrid.h>
#include <sensor_msgs/PointCloud2.h>
#include <std_msgs/String.h>
#include <visualization_msgs/MarkerArray.h>

#include <array>
#include <condition_variable>
#include <memory>
#include <cstdio>
#include <mutex>
#include <sstream>
#include <thread>
#include <utility>

namespace {

class Ros1Node {
 public:
  Ros1Node(ros::NodeHandle& nh, ros::NodeHandle& pnh, const lmsc::CoreOptions& opts)
      : core_(opts), nh_(nh), pnh_(pnh) {
    pnh_.param<std::string>("grid_frame", grid_frame_, "");
    ros::param::get("/run_id", run_id_);
    connect();
    worker_ = std::thread([this] { run(); });
    watch_ = nh_.createWallTimer(ros::WallDuration(1.0), &Ros1Node::watch_master, this);
  }
  ~Ros1Node() { stop(); }
  double warm_up_ms() const { return core_.warm_up_ms(); }

  void stop() {
    watch_.stop();
    {
      std::lock_guard<std::mutex> l(pub_m_);
      sub_.shutdown();
    }
    {
      std::lock_guard<std::mutex> l(m_);
      stop_ = true;
    }
    cv_.notify_all();
    if (worker_.joinable()) worker_.join();
  }

 private:
  void connect() {
    std::lock_guard<std::mutex> l(pub_m_);
    sub_.shutdown();
    if (!grid_frame_.empty()) {
      // A restarted master knows nothing of the old listener's /tf subscriptions, and its /tf_static may
      // say something else: start over with an empty buffer and a listener registered with this master,
      // before the input subscription (which tells publishers the node is ready).
      tf_listener_.reset();
      tf_.clear();
      tf_listener_ = std::make_unique<tf2_ros::TransformListener>(tf_);
    }
    voxels_.shutdown();
    markers_.shutdown();
    status_.shutdown();
    occupancy_.shutdown();
    occupancy_ = pnh_.advertise<nav_msgs::OccupancyGrid>("occupancy", 2);
    voxels_ = pnh_.advertise<sensor_msgs::PointCloud2>("voxels", 2);
    markers_ = pnh_.advertise<visualization_msgs::MarkerArray>("markers", 2);
    status_ = pnh_.advertise<std_msgs::String>("status", 10);
    sub_ = nh_.subscribe("input", 1, &Ros1Node::on_cloud, this, ros::TransportHints().tcpNoDelay());
  }

  void watch_master(const ros::WallTimerEvent&) {
    std::string id;
    if (!ros::master::check() || !ros::param::get("/run_id", id) || id == run_id_) return;
    ROS_WARN("lmsc_node: the master restarted (run_id %s); registering again", id.c_str());
    run_id_ = id;
    connect();
  }

  // grid_frame <- the scan's frame at its stamp as a row-major 4x4; false (and a throttled warning) if tf2
  // has none within 50 ms, and the parameter pose is used.
  bool lookup_pose(const std_msgs::Header& h, std::array<double, 16>& m) {
    geometry_msgs::TransformStamped t;
    try {
      t = tf_.lookupTransform(grid_frame_, h.frame_id, h.stamp, ros::Duration(0.05));
    } catch (const tf2::TransformException& e) {
      ROS_WARN_THROTTLE(5.0, "lmsc_node: no tf %s <- %s (%s); using ~sensor_to_grid", grid_frame_.c_str(),
                        h.frame_id.c_str(), e.what());
      return false;
    }
    const auto& q = t.transform.rotation;
    const auto& p = t.transform.translation;
    const double x = q.x, y = q.y, z = q.z, w = q.w;
    m = {1 - 2 * (y * y + z * z), 2 * (x * y - z * w),     2 * (x * z + y * w),     p.x,
         2 * (x * y + z * w),     1 - 2 * (x * x + z * z), 2 * (y * z - x * w),     p.y,
         2 * (x * z - y * w),     2 * (y * z + x * w),     1 - 2 * (x * x + y * y), p.z,
         0,                       0,                       0,                       1};
    return true;
  }

  void on_cloud(const sensor_msgs::PointCloud2ConstPtr& msg) {
    {
      std::lock_guard<std::mutex> l(m_);
      if (pending_) {
        ++dropped_;
        ROS_WARN_THROTTLE(5.0, "lmsc_node: dropped a stale scan (%zu so far)", dropped_);
      }
      pending_ = msg;
    }
    cv_.notify_one();
  }

  void run() {
    for (;;) {
      sensor_msgs::PointCloud2ConstPtr msg;
      {
        std::unique_lock<std::mutex> l(m_);
        cv_.wait(l, [this] { return stop_ || pending_; });
        if (stop_) return;
        msg.swap(pending_);
      }
      process(*msg);
    }
  }

  void process(const sensor_msgs::PointCloud2& msg) {
    std::vector<LmscPointField> fields;
    const LmscPointCloud2 cloud = lmsc::borrow_cloud(msg, fields);

    std::array<double, 16> pose;
    const bool from_tf = !grid_frame_.empty() && lookup_pose(msg.header, pose);
    // The status says which pose placed this scan: tf2's, the parameter's, or the parameter's because tf2
    // had none (a robot whose tf tree broke must not look like one that runs fine).
    const char* pose_source = from_tf ? "tf" : grid_frame_.empty() ? "param" : "param_tf_failed";
    if (!grid_frame_.empty() && !from_tf) ++tf_failed_;
    lmsc::Result r;
    try {
      r = core_.complete(cloud, from_tf ? pose.data() : nullptr);
    } catch (const std::invalid_argument& e) {
      ++rejected_;
      ROS_WARN_THROTTLE(5.0, "lmsc_node: rejected a PointCloud2 (frame %s, %zu rejected so far): %s",
                        msg.header.frame_id.c_str(), rejected_, e.what());
      return;
    } catch (const std::exception& e) {
      ++rejected_;
      ROS_ERROR_THROTTLE(5.0, "lmsc_node: completion failed: %s", e.what());
      return;
    }
    // Everything is built before anything is published.
    sensor_msgs::PointCloud2 out;
    out.header = msg.header;
    out.height = 1;
    out.width = static_cast<uint32_t>(r.num_points);
    for (const auto& f : lmsc::out_fields()) {
      sensor_msgs::PointField pf;
      pf.name = f.name;
      pf.offset = f.offset;
      pf.datatype = f.datatype;
      pf.count = 1;
      out.fields.push_back(pf);
    }
    out.is_bigendian = false;
    out.point_step = lmsc::kOutPointStep;
    out.row_step = out.point_step * out.width;
    out.is_dense = true;
    out.data.swap(r.cloud);

    visualization_msgs::MarkerArray ma;
    visualization_msgs::Marker clear;
    clear.header = msg.header;
    clear.action = visualization_msgs::Marker::DELETEALL;
    ma.markers.push_back(clear);
    for (const auto& kv : r.per_class) {
      const LmscClass& k = core_.cls(kv.first);
      visualization_msgs::Marker m;
      m.header = msg.header;
      m.ns = k.name;
      m.id = kv.first;
      m.type = visualization_msgs::Marker::CUBE_LIST;
      m.action = visualization_msgs::Marker::ADD;
      m.pose.orientation.w = 1.0;
      m.scale.x = m.scale.y = m.scale.z = r.voxel_size;
      m.color.r = k.color[0] / 255.0f;
      m.color.g = k.color[1] / 255.0f;
      m.color.b = k.color[2] / 255.0f;
      m.color.a = 1.0f;
      m.points.reserve(kv.second.size());
      for (const auto& c : kv.second) {
        geometry_msgs::Point p;
        p.x = c[0];
        p.y = c[1];
        p.z = c[2];
        m.points.push_back(p);
      }
      ma.markers.push_back(std::move(m));
    }

    std_msgs::String st;
    char buf[384];
    size_t dropped;
    {
      std::lock_guard<std::mutex> l(m_);
      dropped = dropped_;
    }
    std::snprintf(buf, sizeof buf,
                  "seq=%u stamp=%u.%09u scale=%u latency_ms=%.2f points_in=%zu points_kept=%zu voxels=%zu "
                  "dropped=%zu rejected=%zu pose=%s tf_failed=%zu",
                  msg.header.seq, msg.header.stamp.sec, msg.header.stamp.nsec, r.scale, r.latency_ms, r.points_in,
                  r.points_kept, r.num_points, dropped, rejected_, pose_source, tf_failed_);
    st.data = buf;

    nav_msgs::OccupancyGrid grid;
    if (r.occupancy) {
      const lmsc::Occupancy& o = *r.occupancy;
      grid.header = msg.header;
      grid.info.map_load_time = msg.header.stamp;
      grid.info.resolution = o.resolution;
      grid.info.width = o.width;
      grid.info.height = o.height;
      grid.info.origin.position.x = o.position[0];
      grid.info.origin.position.y = o.position[1];
      grid.info.origin.position.z = o.position[2];
      grid.info.origin.orientation.x = o.orientation[0];
      grid.info.origin.orientation.y = o.orientation[1];
      grid.info.origin.orientation.z = o.orientation[2];
      grid.info.origin.orientation.w = o.orientation[3];
      grid.data = o.data;
    }

    std::lock_guard<std::mutex> l(pub_m_);
    voxels_.publish(out);
    markers_.publish(ma);
    if (r.occupancy) occupancy_.publish(grid);
    status_.publish(st);
  }

  lmsc::Core core_;
  ros::NodeHandle nh_, pnh_;
  std::mutex pub_m_;  // guards the publishers and the subscriber (re-created by watch_master)
  ros::Publisher voxels_, markers_, status_, occupancy_;
  ros::Subscriber sub_;
  ros::WallTimer watch_;
  std::string run_id_;
  std::string grid_frame_;
  tf2_ros::Buffer tf_;
  std::unique_ptr<tf2_ros::TransformListener> tf_listener_;
  std::mutex m_;
  std::condition_variable cv_;
  sensor_msgs::PointCloud2ConstPtr pending_;
  bool stop_ = false;
  size_t dropped_ = 0;
  size_t rejected_ = 0;  // worker thread only
  size_t tf_failed_ = 0;  // worker thread only: scans placed by ~sensor_to_grid because tf2 had no pose
  std::thread worker_;
};

// A list of class ids: a YAML list ([9, 10]) from a launch file or rosparam, or the string "9,10" that a
// command-line _name:=9,10 gives (roscpp keeps such values as strings).
std::vector<uint8_t> class_list(ros::NodeHandle& pnh, const char* name) {
  XmlRpc::XmlRpcValue v;
  pnh.getParam(name, v);
  std::vector<int> ids;
  const std::string bad = std::string("~") + name + " must be a list of class ids 1..255, like [9, 10] or \"9,10\"";
  if (v.getType() == XmlRpc::XmlRpcValue::TypeArray) {
    for (int i = 0; i < v.size(); ++i) {
      if (v[i].getType() != XmlRpc::XmlRpcValue::TypeInt) throw std::invalid_argument(bad);
      ids.push_back(static_cast<int>(v[i]));
    }
  } else if (v.getType() == XmlRpc::XmlRpcValue::TypeString) {
    std::string text = static_cast<std::string>(v);
    for (char& c : text)
      if (c == ',' || c == '[' || c == ']') c = ' ';
    std::istringstream in(text);
    int id;
    while (in >> id) ids.push_back(id);
    if (!in.eof()) throw std::invalid_argument(bad);
  } else if (v.getType() == XmlRpc::XmlRpcValue::TypeInt) {
    ids.push_back(static_cast<int>(v));
  } else {
    throw std::invalid_argument(bad);
  }
  std::vector<uint8_t> out;
  for (int id : ids) {
    if (id < 1 || id > 255) throw std::invalid_argument(bad + ", not " + std::to_string(id));
    out.push_back(static_cast<uint8_t>(id));
  }
  return out;
}

lmsc::CoreOptions read_params(ros::NodeHandle& pnh) {
  lmsc::CoreOptions o;
  if (!pnh.getParam("models_dir", o.models_dir)) throw std::invalid_argument("~models_dir is not set");
  pnh.param<std::string>("ort_library", o.ort_library, "");
  int threads = 2, scale = 4;
  pnh.param("threads", threads, 2);
  pnh.param("scale", scale, 4);
  pnh.param("deadline_ms", o.deadline_ms, 0.0);
  pnh.param("observed", o.observed, true);
  if (pnh.hasParam("gate")) {
    // rosparam reads YAML 1.1, where an unquoted on/off is a bool: take it as the same word.
    XmlRpc::XmlRpcValue v;
    pnh.getParam("gate", v);
    std::string g = v.getType() == XmlRpc::XmlRpcValue::TypeBoolean  ? (static_cast<bool&>(v) ? "on" : "off")
                    : v.getType() == XmlRpc::XmlRpcValue::TypeString ? static_cast<std::string&>(v)
                                                                      : "";
    if (g == "auto") o.gate = LMSC_GATE_AUTO;
    else if (g == "on") o.gate = LMSC_GATE_ON;
    else if (g == "off") o.gate = LMSC_GATE_OFF;
    else throw std::invalid_argument("~gate must be auto, on or off");
  }
  if (threads < 0 || scale < 1) throw std::invalid_argument("~threads must be >= 0 and ~scale one of 1, 2, 4, 8");
  o.threads = static_cast<uint32_t>(threads);
  o.scale = static_cast<uint32_t>(scale);
  pnh.param("occupancy", o.occupancy, true);
  for (const char* name : {"obstacle_classes", "ground_classes"}) {
    if (!pnh.hasParam(name)) continue;
    (std::string(name) == "obstacle_classes" ? o.obstacle_classes : o.ground_classes) = class_list(pnh, name);
  }
  const std::pair<const char*, std::optional<float>*> heights[] = {
      {"band_min", &o.band_min}, {"band_max", &o.band_max}, {"nominal_ground_z", &o.nominal_ground_z}};
  for (const auto& [name, field] : heights) {
    if (!pnh.hasParam(name)) continue;
    double v;
    if (!pnh.getParam(name, v)) throw std::invalid_argument(std::string("~") + name + " must be a number (metres)");
    *field = static_cast<float>(v);
  }
  std::vector<double> pose;
  if (pnh.getParam("sensor_to_grid", pose)) {
    if (pose.size() != 16) throw std::invalid_argument("~sensor_to_grid must hold 16 numbers (row-major 4x4)");
    std::copy(pose.begin(), pose.end(), o.sensor_to_grid.begin());
    o.has_pose = true;
  }
  return o;
}

}  // namespace

int main(int argc, char** argv) {
  ros::init(argc, argv, "lmsc_node");  // installs a SIGINT handler that calls ros::shutdown()
  ros::NodeHandle nh, pnh("~");
  try {
    const lmsc::CoreOptions opts = read_params(pnh);
    {
      Ros1Node node(nh, pnh, opts);
      ROS_INFO("lmsc_node: lmsc %s, onnxruntime %s, models %s, %s, warmed up in %.0f ms", lmsc_version(),
               lmsc_ort_library() ? lmsc_ort_library() : "(not loaded)", opts.models_dir.c_str(),
               opts.deadline_ms > 0 ? ("deadline " + std::to_string(opts.deadline_ms) + " ms").c_str()
                                    : ("scale 1:" + std::to_string(opts.scale)).c_str(),
               node.warm_up_ms());
      ros::AsyncSpinner spinner(1);
      spinner.start();
      ros::waitForShutdown();
      spinner.stop();
      node.stop();  // joins the worker; the engine is freed as `node` goes out of scope
    }
    std::fprintf(stderr, "lmsc_node: shut down (engine freed)\n");  // rosconsole is down by now
  } catch (const std::exception& e) {
    ROS_FATAL("lmsc_node: %s", e.what());
    return 1;
  }
  return 0;
}
