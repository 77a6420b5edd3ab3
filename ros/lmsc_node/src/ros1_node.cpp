// lmsc_node for ROS 1 (roscpp): a thin wrapper around lmsc::Core.
//
// Subscribes:  ~input (sensor_msgs/PointCloud2; remap it to the LiDAR topic)
// Publishes, stamped with the input header:
//   ~voxels  (sensor_msgs/PointCloud2: x, y, z float32 voxel centres, class uint8, rgb packed float32)
//   ~markers (visualization_msgs/MarkerArray: one CUBE_LIST per class)
//   ~status  (std_msgs/String: "seq=.. stamp=.. scale=.. latency_ms=.. points_in=.. points_kept=.. voxels=.. dropped=..")
// Parameters: ~models_dir, ~ort_library, ~threads (2), ~scale (4), ~deadline_ms (0: fixed scale),
//   ~observed (true: no voxel the scan hit is labelled empty; false: the graph's own arg-max),
//   ~sensor_to_grid (16 doubles, row-major; absent: mounted like KITTI's HDL-64E), ~grid_frame (when set
//   and tf2 has grid_frame <- the scan's frame at its stamp, that transform is the pose; else the above).
//
// Scans are completed on a worker thread from a one-slot mailbox: a scan arriving while the previous one
// is still being completed replaces the waiting one, and the replaced scan counts as dropped.
// roscpp does not register again with a restarted master, so a 1 Hz timer watches the master's /run_id
// (new at every roscore start) and re-creates the subscription and publishers when it changes.

#include "lmsc_core.h"

#include <ros/ros.h>
#include <tf2_ros/buffer.h>
#include <tf2_ros/transform_listener.h>
#include <sensor_msgs/PointCloud2.h>
#include <std_msgs/String.h>
#include <visualization_msgs/MarkerArray.h>

#include <array>
#include <condition_variable>
#include <memory>
#include <cstdio>
#include <mutex>
#include <thread>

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
    char buf[320];
    size_t dropped;
    {
      std::lock_guard<std::mutex> l(m_);
      dropped = dropped_;
    }
    std::snprintf(buf, sizeof buf,
                  "seq=%u stamp=%u.%09u scale=%u latency_ms=%.2f points_in=%zu points_kept=%zu voxels=%zu "
                  "dropped=%zu rejected=%zu",
                  msg.header.seq, msg.header.stamp.sec, msg.header.stamp.nsec, r.scale, r.latency_ms, r.points_in,
                  r.points_kept, r.num_points, dropped, rejected_);
    st.data = buf;

    std::lock_guard<std::mutex> l(pub_m_);
    voxels_.publish(out);
    markers_.publish(ma);
    status_.publish(st);
  }

  lmsc::Core core_;
  ros::NodeHandle nh_, pnh_;
  std::mutex pub_m_;  // guards the publishers and the subscriber (re-created by watch_master)
  ros::Publisher voxels_, markers_, status_;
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
  std::thread worker_;
};

lmsc::CoreOptions read_params(ros::NodeHandle& pnh) {
  lmsc::CoreOptions o;
  if (!pnh.getParam("models_dir", o.models_dir)) throw std::invalid_argument("~models_dir is not set");
  pnh.param<std::string>("ort_library", o.ort_library, "");
  int threads = 2, scale = 4;
  pnh.param("threads", threads, 2);
  pnh.param("scale", scale, 4);
  pnh.param("deadline_ms", o.deadline_ms, 0.0);
  pnh.param("observed", o.observed, true);
  if (threads < 0 || scale < 1) throw std::invalid_argument("~threads must be >= 0 and ~scale one of 1, 2, 4, 8");
  o.threads = static_cast<uint32_t>(threads);
  o.scale = static_cast<uint32_t>(scale);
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
      ROS_INFO("lmsc_node: lmsc %s, models %s, %s", lmsc_version(), opts.models_dir.c_str(),
               opts.deadline_ms > 0 ? ("deadline " + std::to_string(opts.deadline_ms) + " ms").c_str()
                                    : ("scale 1:" + std::to_string(opts.scale)).c_str());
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
