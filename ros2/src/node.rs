//! The node on DDS: a ros2-client context and node with the declared parameters (and the parameter
//! services its spinner answers), the input and tf subscriptions read on the calling thread, and a
//! worker thread that completes the newest scan and publishes its outputs.
//!
//! QoS: the input is read best effort (a best-effort reader matches both best-effort and reliable
//! writers; LiDAR drivers publish with the sensor-data profile), keep-last 1; `/tf` best effort
//! keep-last 100, `/tf_static` reliable and transient-local (late joiners get the static frames);
//! the outputs reliable, volatile, keep-last 2 (status 10).

use crate::args::RosArgs;
use crate::log::{Level, Logger};
use crate::mailbox::Mailbox;
use crate::msg::{
    self, Header, MarkerArray, OccupancyGrid, PointCloud2, StringMsg, TfMessage, Typed,
};
use crate::occupancy;
use crate::output::{self, ClassTable, PoseSource, Status};
use crate::params::{self, Params};
use crate::tf::TfBuffer;
use crate::Error;
use futures::{pin_mut, FutureExt, StreamExt};
use lmsc_runtime::anytime::AnytimeScale;
use lmsc_runtime::embed::{check_point_input, complete_cloud};
use lmsc_runtime::engine::{Engine, EngineOptions, Verify};
use lmsc_runtime::voxelize::SensorPose;
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{
    Context, Message, Name, Node, NodeName, NodeOptions, ParameterValue, Publisher, QosProfile,
    Subscription,
};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const THROTTLE: Duration = Duration::from_secs(5);

/// Opens the models as the parameters ask: only the fixed scale's graph, or every graph for the
/// anytime mode; each checked to take points with the SemanticKITTI geometry.
pub fn open_engine(p: &Params) -> Result<Engine, Error> {
    let options = EngineOptions {
        ort_library: p.ort_library.clone(),
        threads: (p.threads > 0).then_some(p.threads),
        // Between scans the worker waits for DDS; spinning ORT threads would take the cores the
        // receive loop and the other nodes of the robot need.
        spinning: Some(false),
        scales: (p.deadline_ms <= 0.0).then(|| vec![p.scale]),
        observed: p.observed,
        gate: p.gate,
        // Unattended, as the C API: a graph without a manifest digest is refused, not run.
        verify: Verify::Strict,
        ..EngineOptions::default()
    };
    let engine = Engine::open_with(&p.models_dir, &options).map_err(|e| {
        Error::Engine(format!(
            "cannot open {} as LMSC models: {e:#}",
            p.models_dir.display()
        ))
    })?;
    for s in engine.scales() {
        check_point_input(&engine, s).map_err(|e| Error::Engine(format!("{e:#}")))?;
    }
    if p.deadline_ms <= 0.0 && !engine.scales().contains(&p.scale) {
        return Err(Error::Engine(format!(
            "the models in {} lack scale 1:{}",
            p.models_dir.display(),
            p.scale.factor()
        )));
    }
    Ok(engine)
}

/// `ROS_DOMAIN_ID`, 0 when unset, as rcl reads it.
fn domain_id() -> Result<u16, Error> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(s) if s.trim().is_empty() => Ok(0),
        Ok(s) => s
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|&d| d <= 232)
            .ok_or_else(|| {
                Error::Config(format!("ROS_DOMAIN_ID={s:?}: expected a domain id 0..=232"))
            }),
    }
}

fn dds<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> Error + '_ {
    move |e| Error::Dds(format!("{what}: {e}"))
}

/// The publishers the worker owns.
struct Outputs {
    voxels: Publisher<PointCloud2>,
    markers: Publisher<MarkerArray>,
    status: Publisher<StringMsg>,
    /// `None` with `occupancy:=false`.
    occupancy: Option<Publisher<OccupancyGrid>>,
}

/// What the worker needs besides its mailbox.
struct Worker {
    engine: Engine,
    classes: ClassTable,
    params: Params,
    anytime: Option<AnytimeScale>,
    tf: Arc<Mutex<TfBuffer>>,
    out: Outputs,
    mailbox: Arc<Mailbox<PointCloud2>>,
    rejected: Arc<AtomicU64>,
    seq: u64,
    log: Arc<Logger>,
}

impl Worker {
    fn run(mut self) {
        while let Some(msg) = self.mailbox.take() {
            self.seq += 1;
            if let Err(e) = self.process(&msg) {
                let n = self.rejected.fetch_add(1, Ordering::Relaxed) + 1;
                let (kind, level) = match e {
                    Error::Message(_) => ("rejected", Level::Warn),
                    _ => ("failed", Level::Error),
                };
                self.log.throttled(kind, THROTTLE, level, || {
                    format!(
                        "rejected a PointCloud2 (frame {:?}, {n} rejected so far): {e}",
                        msg.header.frame_id
                    )
                });
            }
        }
    }

    /// The pose for a scan stamped `h`, and where it came from.
    fn pose(&self, h: &Header) -> (Option<SensorPose>, PoseSource) {
        let param = self.params.pose();
        if self.params.grid_frame.is_empty() {
            let src = if param.is_some() {
                PoseSource::Parameter
            } else {
                PoseSource::Kitti
            };
            return (param, src);
        }
        let found = {
            let tf = self.tf.lock().unwrap_or_else(|p| p.into_inner());
            tf.lookup(&self.params.grid_frame, &h.frame_id)
        };
        if let Some(pose) = found.and_then(|r| SensorPose::from_matrix(r.matrix()).ok()) {
            return (Some(pose), PoseSource::Tf);
        }
        let src = if param.is_some() {
            PoseSource::FallbackParameter
        } else {
            PoseSource::FallbackKitti
        };
        self.log.throttled("no_tf", THROTTLE, Level::Warn, || {
            format!(
                "no tf {} <- {:?} yet; using {}",
                self.params.grid_frame,
                h.frame_id,
                if param.is_some() {
                    "the sensor_to_grid parameter"
                } else {
                    "the KITTI mount"
                }
            )
        });
        (param, src)
    }

    fn process(&mut self, msg: &PointCloud2) -> Result<(), Error> {
        let (pose, source) = self.pose(&msg.header);
        let scale = self
            .anytime
            .as_ref()
            .map_or(self.params.scale, AnytimeScale::next);
        let t0 = Instant::now();
        let s = output::with_borrowed(msg, |cloud| {
            complete_cloud(&self.engine, cloud, pose.as_ref(), scale)
                .map_err(|e| Error::Engine(format!("completion failed: {e:#}")))
        })?;
        let input = s.input.unwrap_or_default();
        if input.kept == 0 {
            return Err(Error::Message(format!(
                "no finite point in range ({} points in the cloud); nothing published",
                input.points
            )));
        }
        let (cloud, markers) = output::build(&msg.header, &s, pose.as_ref(), &self.classes)?;
        let options = &self.params.occupancy.options;
        let grid = self
            .out
            .occupancy
            .as_ref()
            .map(|_| occupancy::build(&msg.header, &s, pose.as_ref(), options))
            .transpose()?;
        let latency_ms = t0.elapsed().as_secs_f64() * 1e3;
        if let Some(a) = self.anytime.as_mut() {
            a.record(scale, latency_ms);
        }
        let status = Status {
            seq: self.seq,
            stamp: msg.header.stamp,
            scale: scale.factor(),
            latency_ms,
            points_in: input.points,
            points_kept: input.kept,
            voxels: cloud.width as usize,
            dropped: self.mailbox.dropped(),
            rejected: self.rejected.load(Ordering::Relaxed),
            pose: source,
        };
        let text = status.to_string();
        self.log.log(Level::Debug, &text);
        let grid_sent = match (&self.out.occupancy, grid) {
            (Some(p), Some(g)) => p.publish(g).map_err(|e| e.to_string()),
            _ => Ok(()),
        };
        let sent = [
            self.out.voxels.publish(cloud).map_err(|e| e.to_string()),
            self.out.markers.publish(markers).map_err(|e| e.to_string()),
            grid_sent,
            self.out
                .status
                .publish(StringMsg { data: text })
                .map_err(|e| e.to_string()),
        ];
        for e in sent.into_iter().filter_map(Result::err) {
            self.log.throttled("publish", THROTTLE, Level::Warn, || {
                format!("publishing failed: {e}")
            });
        }
        Ok(())
    }
}

/// Runs the node until `stop` yields (or closes); then stops the worker, waiting for a scan in flight at
/// most `grace`.
pub fn run(
    args: &RosArgs,
    p: Params,
    stop: async_channel::Receiver<()>,
    grace: Duration,
) -> Result<(), Error> {
    let level = args
        .log_level
        .as_deref()
        .and_then(Level::parse)
        .unwrap_or(Level::Info);
    let log = Arc::new(Logger::new(&args.node_name, level));
    let engine = open_engine(&p)?;
    let classes = ClassTable::of(&engine)?;
    let anytime = if p.deadline_ms > 0.0 {
        Some(
            AnytimeScale::new(&engine.scales(), p.deadline_ms)
                .map_err(|e| Error::Engine(format!("{e:#}")))?,
        )
    } else {
        None
    };
    // Once the engine is known good: a graph's first run is cold (about twice a warm one at 1:1),
    // so pay it before the first scan.
    let warm = engine
        .warm_up()
        .map_err(|e| Error::Engine(format!("warming up the engine: {e:#}")))?;
    let warm_ms = warm
        .iter()
        .map(|(_, t)| t.as_secs_f64() * 1e3)
        .fold(0.0, f64::max);

    let participant = DomainParticipantBuilder::new(domain_id()?)
        .build()
        .map_err(dds("creating the DDS participant"))?;
    let context =
        Context::from_domain_participant(participant).map_err(dds("creating the ROS 2 context"))?;
    let name = NodeName::new(&args.namespace, &args.node_name)
        .map_err(|e| Error::Config(format!("node name {}: {e:?}", args.fully_qualified_name())))?;
    let mut options = NodeOptions::new().enable_rosout(false);
    let declared = p.declared();
    for (n, v) in &declared {
        options = options.declare_parameter(n, v.clone());
    }
    let fixed: Vec<(String, ParameterValue)> = declared
        .into_iter()
        .map(|(n, v)| (n.to_string(), v))
        .collect();
    options =
        options.parameter_validator(Box::new(move |name, value| read_only(&fixed, name, value)));
    let mut node = context
        .new_node(name, options)
        .map_err(dds("creating the node"))?;
    if p.use_sim_time {
        node.set_parameter("use_sim_time", ParameterValue::Boolean(true))
            .map_err(|e| Error::Config(format!("use_sim_time: {e}")))?;
    }
    let spinner = node
        .spinner()
        .map_err(dds("starting the parameter services"))?;
    let spin = std::thread::Builder::new()
        .name("ros2-spinner".into())
        .spawn(move || futures::executor::block_on(spinner.spin()))
        .map_err(|e| Error::Dds(format!("cannot start the spinner thread: {e}")))?;

    let reliable = QosProfile::publisher_default().reliability(Reliability::Reliable {
        when_full: WhenFull::Wait(Duration::from_millis(100)),
    });
    let out_qos = reliable.clone().history(History::KeepLast { depth: 2 });
    let out = Outputs {
        voxels: publisher(&mut node, args, "~/voxels", &out_qos)?,
        markers: publisher(&mut node, args, "~/markers", &out_qos)?,
        status: publisher(
            &mut node,
            args,
            "~/status",
            &reliable.clone().history(History::KeepLast { depth: 10 }),
        )?,
        occupancy: p
            .occupancy
            .enabled
            .then(|| publisher(&mut node, args, "~/occupancy", &out_qos))
            .transpose()?,
    };
    let sensor_qos = QosProfile::subscription_default()
        .reliability(Reliability::BestEffort)
        .history(History::KeepLast { depth: 1 });
    let input_topic = args.resolve_topic("input")?;
    let clouds: Subscription<PointCloud2> = subscription(&mut node, args, "input", &sensor_qos)?;
    let want_tf = !p.grid_frame.is_empty();
    let tf_qos = QosProfile::subscription_default().history(History::KeepLast { depth: 100 });
    let static_qos = reliable
        .clone()
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 100 });
    let tf_sub: Option<Subscription<TfMessage>> = want_tf
        .then(|| subscription(&mut node, args, "/tf", &tf_qos))
        .transpose()?;
    let tf_static_sub: Option<Subscription<TfMessage>> = want_tf
        .then(|| subscription(&mut node, args, "/tf_static", &static_qos))
        .transpose()?;

    let mailbox = Arc::new(Mailbox::default());
    let rejected = Arc::new(AtomicU64::new(0));
    let tf = Arc::new(Mutex::new(TfBuffer::default()));
    let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
    let worker = Worker {
        engine,
        classes,
        params: p.clone(),
        anytime,
        tf: Arc::clone(&tf),
        out,
        mailbox: Arc::clone(&mailbox),
        rejected: Arc::clone(&rejected),
        seq: 0,
        log: Arc::clone(&log),
    };
    let work = std::thread::Builder::new()
        .name("lmsc-worker".into())
        .spawn(move || {
            worker.run();
            let _ = done_tx.send(());
        })
        .map_err(|e| Error::Engine(format!("cannot start the worker thread: {e}")))?;
    log.info(&format!(
        "lmsc {} on {input_topic}, models {} (warmed up in {warm_ms:.0} ms), {}, pose {}; outputs \
         {}/{{voxels,markers,status{}}}",
        env!("CARGO_PKG_VERSION"),
        p.models_dir.display(),
        if p.deadline_ms > 0.0 {
            format!("deadline {} ms", p.deadline_ms)
        } else {
            format!("scale 1:{}", p.scale.factor())
        },
        if want_tf {
            format!("from tf {} <- the cloud's frame", p.grid_frame)
        } else if p.sensor_to_grid.is_some() {
            "sensor_to_grid".into()
        } else {
            "KITTI mount".into()
        },
        args.fully_qualified_name(),
        if p.occupancy.enabled {
            ",occupancy"
        } else {
            ""
        }
    ));

    receive(
        &clouds,
        tf_sub.as_ref(),
        tf_static_sub.as_ref(),
        &mailbox,
        &tf,
        &rejected,
        &log,
        &stop,
    );

    mailbox.close();
    let finished = done_rx.recv_timeout(grace).is_ok();
    if finished {
        let _ = work.join();
    } else {
        log.warn(&format!(
            "a scan is still being completed {} ms after the stop; leaving it",
            grace.as_millis()
        ));
    }
    node.stop_spinner();
    let _ = spin.join();
    drop((clouds, tf_sub, tf_static_sub));
    drop(node);
    drop(context);
    if finished {
        eprintln!("lmsc_node: shut down (engine freed)");
    }
    Ok(())
}

/// Refuses every change after start-up: the engine and the subscriptions were made from these values.
fn read_only(
    fixed: &[(String, ParameterValue)],
    name: &str,
    value: &ParameterValue,
) -> ros2_client::parameters::SetParametersResult {
    match fixed.iter().find(|(n, _)| n == name) {
        Some((_, v)) if format!("{v:?}") == format!("{value:?}") => Ok(()),
        Some(_) => Err(format!(
            "{name} is read-only while the node runs: restart it with -p {name}:=VALUE"
        )),
        None => Err(format!(
            "lmsc_node has no parameter {name:?}; it declares {}",
            params::NAMES.join(", ")
        )),
    }
}

fn publisher<M: Message + Typed>(
    node: &mut Node,
    args: &RosArgs,
    name: &str,
    qos: &QosProfile,
) -> Result<Publisher<M>, Error> {
    let topic_name = args.resolve_topic(name)?;
    let n = Name::parse(&topic_name)
        .map_err(|e| Error::Config(format!("topic {topic_name}: {e:?}")))?;
    let topic = node
        .create_topic(&n, msg::type_name::<M>(), qos)
        .map_err(dds("creating a topic"))?;
    node.create_publisher(&topic, Some(qos.clone()))
        .map_err(dds("creating a publisher"))
}

fn subscription<M: Message + Typed + 'static>(
    node: &mut Node,
    args: &RosArgs,
    name: &str,
    qos: &QosProfile,
) -> Result<Subscription<M>, Error> {
    let topic_name = args.resolve_topic(name)?;
    let n = Name::parse(&topic_name)
        .map_err(|e| Error::Config(format!("topic {topic_name}: {e:?}")))?;
    let topic = node
        .create_topic(&n, msg::type_name::<M>(), qos)
        .map_err(dds("creating a topic"))?;
    node.create_subscription(&topic, Some(qos.clone()))
        .map_err(dds("creating a subscription"))
}

type TfItem = (
    ros2_client::ReadResult<(TfMessage, ros2_client::MessageInfo)>,
    bool,
);

/// A tf subscription's messages tagged static or not; nothing when there is no subscription.
fn tf_stream(
    sub: Option<&Subscription<TfMessage>>,
    is_static: bool,
) -> futures::stream::LocalBoxStream<'_, TfItem> {
    match sub {
        Some(s) => s.async_stream().map(move |r| (r, is_static)).boxed_local(),
        None => futures::stream::pending().boxed_local(),
    }
}

/// The receive loop: scans into the mailbox, transforms into the buffer, until `stop`.
#[allow(clippy::too_many_arguments)]
fn receive(
    clouds: &Subscription<PointCloud2>,
    tf: Option<&Subscription<TfMessage>>,
    tf_static: Option<&Subscription<TfMessage>>,
    mailbox: &Mailbox<PointCloud2>,
    buffer: &Mutex<TfBuffer>,
    rejected: &AtomicU64,
    log: &Logger,
    stop: &async_channel::Receiver<()>,
) {
    let add_tf = |m: TfMessage, is_static: bool| {
        let mut b = buffer.lock().unwrap_or_else(|p| p.into_inner());
        let before = b.refused;
        b.add(&m, is_static);
        if b.refused > before {
            let n = b.refused;
            log.throttled("bad_tf", THROTTLE, Level::Warn, || {
                format!("ignored a malformed transform ({n} so far): non-finite, zero rotation or no frame name")
            });
        }
    };
    futures::executor::block_on(async {
        let scans = clouds.async_stream();
        pin_mut!(scans);
        let tfs = futures::stream::select(tf_stream(tf, false), tf_stream(tf_static, true)).fuse();
        pin_mut!(tfs);
        let stopped = stop.recv().fuse();
        pin_mut!(stopped);
        loop {
            futures::select! {
                _ = stopped => break,
                r = scans.select_next_some() => match r {
                    Ok((m, _)) => {
                        if let Some(n) = mailbox.put(m) {
                            log.throttled("dropped", THROTTLE, Level::Warn, || {
                                format!("dropped a stale scan ({n} so far)")
                            });
                        }
                    }
                    Err(e) => {
                        let n = rejected.fetch_add(1, Ordering::Relaxed) + 1;
                        log.throttled("rejected", THROTTLE, Level::Warn, || {
                            format!("rejected a PointCloud2 ({n} rejected so far): not a readable message: {e}")
                        });
                    }
                },
                r = tfs.select_next_some() => match r {
                    (Ok((m, _)), is_static) => add_tf(m, is_static),
                    (Err(e), _) => log.throttled("bad_tf", THROTTLE, Level::Warn, || {
                        format!("ignored an unreadable TFMessage: {e}")
                    }),
                },
            }
        }
    });
}
