//! An independent ROS 2 peer for tracker-homing's interop tests.
//!
//! It joins a Zenoh router the way a ROS 2 node under `rmw_zenoh_cpp` does, through the ROS 2
//! layer of the `natnet_zenoh` crate, and is driven by a line protocol: JSON events on stdout,
//! one per line, and commands on stdin (see `tests/interop/README.md`). Logs go to stderr
//! (`RUST_LOG`, `warn` by default).

mod events;

use std::collections::HashMap;
use std::io::{BufRead, IsTerminal};
use std::process::ExitCode;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use clap::Parser;
use natnet_zenoh::ros::msgs::diagnostic_msgs::DiagnosticArray;
use natnet_zenoh::ros::msgs::builtin_interfaces::Time;
use natnet_zenoh::ros::msgs::geometry_msgs::{Point, Pose, PoseStamped, Quaternion};
use natnet_zenoh::ros::msgs::std_msgs::Header;
use natnet_zenoh::ros::msgs::std_srvs::{Trigger, TriggerRequest};
use natnet_zenoh::ros::msgs::tf2_msgs::TFMessage;
use natnet_zenoh::ros::names::{
    NameError, expand_topic_name, normalize_namespace, validate_namespace, validate_node_name,
};
use natnet_zenoh::ros::context::parse_overrides;
use natnet_zenoh::ros::{
    Client, Context, ContextOptions, Message, Node, Publisher, QosProfile, RosError, Service,
};
use serde_json::json;
use zenoh::Wait;
use zenoh::sample::SampleKind;

use events::emit;

#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Zenoh endpoint of the router to connect to (client mode).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: String,
    /// ROS domain id.
    #[arg(long, default_value_t = 0)]
    domain: u32,
    /// Subscribe geometry_msgs/msg/PoseStamped on this topic (repeatable).
    #[arg(long = "pose-topic", value_name = "TOPIC")]
    pose_topics: Vec<String>,
    /// Subscribe tf2_msgs/msg/TFMessage on /tf and on /tf_static (transient local).
    #[arg(long)]
    tf: bool,
    /// Subscribe diagnostic_msgs/msg/DiagnosticArray on /diagnostics.
    #[arg(long)]
    diagnostics: bool,
    /// Declare a std_srvs/srv/Trigger client for this service before `ready` (repeatable;
    /// `call` declares one on first use otherwise).
    #[arg(long = "client", value_name = "SERVICE")]
    clients: Vec<String>,
    /// Declare a geometry_msgs/msg/PoseStamped publisher on this topic (reliable, volatile,
    /// keep last 10), which the `pose` command publishes on.
    #[arg(long = "publish-pose", value_name = "TOPIC")]
    publish_pose: Option<String>,
    /// Node name.
    #[arg(long, default_value = "ros2_peer")]
    node_name: String,
    /// Node namespace.
    #[arg(long, default_value = "/")]
    namespace: String,
}

/// How long `call SERVICE` waits without a TIMEOUT_S.
const DEFAULT_CALL_TIMEOUT: Duration = Duration::from_secs(10);

/// Every entity the peer keeps declared until it quits.
struct Peer {
    ctx: Context,
    node: Node,
    clients: HashMap<String, Arc<Client<Trigger>>>,
    calls: Vec<JoinHandle<()>>,
    pose_publisher: Option<(String, Publisher<PoseStamped>)>,
    published: u64,
    _entities: Vec<Box<dyn std::any::Any>>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Err(e) = validate_names(&args) {
        eprintln!("ros2-peer: {e}");
        return ExitCode::from(2);
    }
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();

    let mut overrides = vec![
        ("mode".into(), r#""client""#.into()),
        ("connect/endpoints".into(), json!([args.connect]).to_string()),
        ("listen/endpoints".into(), "[]".into()),
        ("scouting/multicast/enabled".into(), "false".into()),
    ];
    // Like rmw_zenoh_cpp, ZENOH_CONFIG_OVERRIDE (`key=value;...`, e.g. the credentials of a
    // user of a router with access control) applies last.
    if let Ok(text) = std::env::var("ZENOH_CONFIG_OVERRIDE") {
        match parse_overrides(&text) {
            Ok(extra) => overrides.extend(extra),
            Err(e) => {
                eprintln!("ros2-peer: ZENOH_CONFIG_OVERRIDE: {e}");
                return ExitCode::from(2);
            }
        }
    }
    let options = ContextOptions {
        domain_id: args.domain,
        overrides,
        // A client session only opens once it reaches the router.
        router_check_attempts: None,
        ..ContextOptions::default()
    };
    let ctx = match Context::new(&options) {
        Ok(ctx) => ctx,
        Err(RosError::Config(e)) => {
            eprintln!("ros2-peer: invalid configuration: {e}");
            return ExitCode::from(2);
        }
        Err(e) => {
            eprintln!("ros2-peer: cannot connect to {}: {e}", args.connect);
            return ExitCode::from(3);
        }
    };
    let mut peer = match Peer::declare(ctx, &args) {
        Ok(peer) => peer,
        Err(e) => {
            eprintln!("ros2-peer: {e}");
            return ExitCode::from(2);
        }
    };
    peer.run_commands();
    peer.quit();
    ExitCode::SUCCESS
}

/// Checks every name before connecting, so that a bad argument exits 2 with nothing on stdout.
fn validate_names(args: &Args) -> Result<(), NameError> {
    validate_node_name(&args.node_name)?;
    let namespace = normalize_namespace(&args.namespace);
    validate_namespace(&namespace)?;
    for name in args.pose_topics.iter().chain(&args.clients).chain(&args.publish_pose) {
        expand_topic_name(name, &args.node_name, &namespace)?;
    }
    Ok(())
}

impl Peer {
    fn declare(ctx: Context, args: &Args) -> Result<Self, RosError> {
        let mut entities: Vec<Box<dyn std::any::Any>> = Vec::new();
        // Every token of the graph, with history so that existing ones are reported too.
        let qos_defaults = ctx.compat().qos_defaults();
        let tokens = ctx
            .session()
            .liveliness()
            .declare_subscriber("@ros2_lv/**")
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let alive = sample.kind() == SampleKind::Put;
                emit(&events::token(key, alive, qos_defaults));
            })
            .wait()
            .map_err(|e| RosError::Zenoh(e.to_string()))?;
        entities.push(Box::new(tokens));

        let node = ctx.create_node(&args.node_name, &args.namespace)?;
        let mut subscriptions = Vec::new();
        for topic in &args.pose_topics {
            let name = node.expand(topic)?;
            let sub = node.create_subscription::<PoseStamped, _>(
                topic,
                QosProfile::keep_last(10),
                move |m, info| emit(&events::pose(&name, &m, info)),
            )?;
            subscriptions.push(subscription_json::<PoseStamped>(sub.entity()));
            entities.push(Box::new(sub));
        }
        if args.tf {
            // tf2's listener QoS: /tf reliable volatile depth 100; /tf_static reliable transient
            // local depth 1, so a late joiner still gets the last static transforms.
            for (topic, qos, is_static) in [
                ("/tf", QosProfile::keep_last(100), false),
                ("/tf_static", QosProfile::transient_local(1), true),
            ] {
                let sub = node.create_subscription::<TFMessage, _>(topic, qos, move |m, info| {
                    emit(&events::tf(is_static, &m, info));
                })?;
                subscriptions.push(subscription_json::<TFMessage>(sub.entity()));
                entities.push(Box::new(sub));
            }
        }
        if args.diagnostics {
            let sub = node.create_subscription::<DiagnosticArray, _>(
                "/diagnostics",
                QosProfile::keep_last(10),
                |m, info| emit(&events::diagnostics(&m, info)),
            )?;
            subscriptions.push(subscription_json::<DiagnosticArray>(sub.entity()));
            entities.push(Box::new(sub));
        }
        let pose_publisher = match &args.publish_pose {
            Some(topic) => Some((
                node.expand(topic)?,
                node.create_publisher::<PoseStamped>(topic, QosProfile::keep_last(10))?,
            )),
            None => None,
        };
        let publishers: Vec<_> = pose_publisher
            .iter()
            .map(|(topic, p)| json!({"topic": topic, "key": p.raw().entity().topic_keyexpr()}))
            .collect();
        let mut peer = Self {
            ctx,
            node,
            clients: HashMap::new(),
            calls: Vec::new(),
            pose_publisher,
            published: 0,
            _entities: entities,
        };
        let mut clients = Vec::new();
        for service in &args.clients {
            let client = peer.client(service)?;
            clients.push(json!({
                "service": client.entity().topic.as_ref().map(|t| t.name.clone()),
                "key": client.entity().topic_keyexpr(),
            }));
        }
        emit(&json!({
            "event": "ready",
            "zid": peer.ctx.zid(),
            "domain": peer.ctx.domain_id(),
            "node": peer.node.fully_qualified_name(),
            "subscriptions": subscriptions,
            "publishers": publishers,
            "clients": clients,
            "types": {
                PoseStamped::TYPE_NAME: PoseStamped::type_hash(),
                TFMessage::TYPE_NAME: TFMessage::type_hash(),
                DiagnosticArray::TYPE_NAME: DiagnosticArray::type_hash(),
                Trigger::TYPE_NAME: Trigger::type_hash(),
            },
        }));
        Ok(peer)
    }

    /// The Trigger client of `service`, declared on first use.
    fn client(&mut self, service: &str) -> Result<Arc<Client<Trigger>>, RosError> {
        let name = self.node.expand(service)?;
        if let Some(client) = self.clients.get(&name) {
            return Ok(Arc::clone(client));
        }
        let client = Arc::new(self.node.create_client::<Trigger>(&name)?);
        self.clients.insert(name, Arc::clone(&client));
        Ok(client)
    }

    /// Reads commands from stdin until `quit` or end of input.
    fn run_commands(&mut self) {
        let stdin = std::io::stdin();
        for line in stdin.lock().lines() {
            let Ok(line) = line else { break };
            let words: Vec<&str> = line.split_whitespace().collect();
            match words.as_slice() {
                [] => {}
                ["quit" | "exit"] => break,
                ["ping", rest @ ..] => emit(&json!({"event": "pong", "id": rest.join(" ")})),
                ["call", service] => self.call(service, DEFAULT_CALL_TIMEOUT),
                ["call", service, timeout] => match timeout
                    .parse()
                    .ok()
                    .and_then(|t| Duration::try_from_secs_f64(t).ok())
                {
                    Some(t) => self.call(service, t),
                    None => command_error(&line, "TIMEOUT_S must be a non-negative number"),
                },
                ["pose", numbers @ ..] => self.publish_pose(&line, numbers),
                _ => command_error(
                    &line,
                    "expected `call SERVICE [TIMEOUT_S]`, `pose X Y Z QX QY QZ QW SEC NANOSEC`, \
                     `ping` or `quit`",
                ),
            }
        }
    }

    /// Publishes one PoseStamped (frame `mocap`) on the `--publish-pose` topic: position [m],
    /// quaternion x y z w, header stamp sec nanosec.
    fn publish_pose(&mut self, line: &str, numbers: &[&str]) {
        let Some((topic, publisher)) = &self.pose_publisher else {
            return command_error(line, "`pose` needs --publish-pose TOPIC");
        };
        let values: Option<Vec<f64>> = numbers.iter().map(|n| n.parse().ok()).collect();
        let (Some(v), 9) = (values, numbers.len()) else {
            return command_error(line, "expected `pose X Y Z QX QY QZ QW SEC NANOSEC`");
        };
        let (Ok(sec), Ok(nanosec)) = (numbers[7].parse::<i32>(), numbers[8].parse::<u32>()) else {
            return command_error(line, "SEC is an i32 and NANOSEC a u32");
        };
        let message = PoseStamped {
            header: Header { stamp: Time { sec, nanosec }, frame_id: "mocap".into() },
            pose: Pose {
                position: Point { x: v[0], y: v[1], z: v[2] },
                orientation: Quaternion { x: v[3], y: v[4], z: v[5], w: v[6] },
            },
        };
        match publisher.publish(&message) {
            Ok(()) => {
                self.published += 1;
                emit(&json!({"event": "published", "topic": topic, "count": self.published}));
            }
            Err(e) => command_error(line, &e.to_string()),
        }
    }

    /// Calls `service` in the background: waits up to `timeout` for a server's liveliness
    /// token (as rclcpp's `wait_for_service`), then for the response with the time left.
    fn call(&mut self, service: &str, timeout: Duration) {
        let client = match self.client(service) {
            Ok(c) => c,
            Err(e) => {
                emit(&call_error(service, "invalid", &e.to_string()));
                return;
            }
        };
        let service = client
            .entity()
            .topic
            .as_ref()
            .map_or_else(|| service.to_owned(), |t| t.name.clone());
        self.calls.push(std::thread::spawn(move || {
            let start = Instant::now();
            // A deadline past what `Instant` can hold waits as long as it can.
            let deadline = start
                .checked_add(timeout)
                .unwrap_or_else(|| start + Duration::from_secs(86_400 * 365));
            emit(&match call_trigger(&client, deadline) {
                Ok(r) => json!({
                    "event": "response",
                    "service": service,
                    "success": r.success,
                    "message": r.message,
                    "elapsed_s": start.elapsed().as_secs_f64(),
                }),
                Err((reason, e)) => call_error(&service, reason, &e),
            });
        }));
    }

    /// Waits for calls in flight, then closes the session.
    fn quit(mut self) {
        for call in self.calls.drain(..) {
            call.join().ok();
        }
        let ctx = self.ctx.clone();
        drop(self);
        if let Err(e) = ctx.session().close().wait() {
            eprintln!("ros2-peer: closing the session: {e}");
        }
    }
}

fn call_trigger(
    client: &Client<Trigger>,
    deadline: Instant,
) -> Result<natnet_zenoh::ros::msgs::std_srvs::TriggerResponse, (&'static str, String)> {
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match client.service_is_ready(left.clamp(Duration::from_millis(100), Duration::from_secs(1)))
        {
            Ok(true) => break,
            Ok(false) if left.is_zero() => {
                let t = client.entity().topic.as_ref();
                return Err((
                    "not_available",
                    format!(
                        "no server token for {} ({} {})",
                        t.map_or("", |t| t.name.as_str()),
                        Trigger::TYPE_NAME,
                        t.map_or("", |t| t.type_hash.as_str()),
                    ),
                ));
            }
            Ok(false) => std::thread::sleep(Duration::from_millis(50).min(left)),
            Err(e) => return Err(("zenoh", e.to_string())),
        }
    }
    let left = deadline.saturating_duration_since(Instant::now());
    client
        .call(&TriggerRequest::default(), left.max(Duration::from_millis(1)))
        .map_err(|e| match e {
            RosError::Timeout => ("timeout", e.to_string()),
            RosError::ServiceError(m) => ("service_error", m),
            RosError::Cdr(_) => ("decode", e.to_string()),
            _ => ("zenoh", e.to_string()),
        })
}

fn call_error(service: &str, reason: &str, error: &str) -> serde_json::Value {
    json!({"event": "call_error", "service": service, "reason": reason, "error": error})
}

fn command_error(line: &str, error: &str) {
    emit(&json!({"event": "command_error", "line": line, "error": error}));
}

fn subscription_json<M: Message>(e: &natnet_zenoh::ros::liveliness::Entity) -> serde_json::Value {
    json!({
        "topic": e.topic.as_ref().map(|t| t.name.clone()),
        "type": M::TYPE_NAME,
        "key": e.topic_keyexpr(),
    })
}
