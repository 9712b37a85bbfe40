//! The JSON events the peer prints on stdout.

use std::io::Write;

use natnet_zenoh::ros::MessageInfo;
use natnet_zenoh::ros::gid::Gid;
use natnet_zenoh::ros::liveliness::{ADMIN_SPACE, Entity, EntityKind};
use natnet_zenoh::ros::msgs::builtin_interfaces::Time;
use natnet_zenoh::ros::msgs::diagnostic_msgs::DiagnosticArray;
use natnet_zenoh::ros::msgs::geometry_msgs::PoseStamped;
use natnet_zenoh::ros::msgs::tf2_msgs::TFMessage;
use natnet_zenoh::ros::qos::QosProfile;
use serde_json::{Map, Value, json};

/// Prints one event as a line on stdout. Zenoh threads and call threads print concurrently:
/// the stdout lock keeps each line whole. A closed stdout is ignored.
pub fn emit(event: &Value) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{event}");
    let _ = out.flush();
}

fn stamp(t: &Time) -> Value {
    json!({"sec": t.sec, "nanosec": t.nanosec})
}

/// The rmw_zenoh attachment of a sample: null when missing or not decodable.
fn attachment(info: &MessageInfo) -> Value {
    info.attachment.as_ref().map_or(Value::Null, |a| {
        json!({
            "sequence_number": a.sequence_number,
            "source_timestamp": a.source_timestamp,
            "source_gid": a.source_gid.to_string(),
        })
    })
}

pub fn pose(topic: &str, m: &PoseStamped, info: &MessageInfo) -> Value {
    let (p, q) = (&m.pose.position, &m.pose.orientation);
    json!({
        "event": "pose",
        "topic": topic,
        "frame_id": m.header.frame_id,
        "stamp": stamp(&m.header.stamp),
        "position": {"x": p.x, "y": p.y, "z": p.z},
        "orientation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w},
        "attachment": attachment(info),
    })
}

pub fn tf(is_static: bool, m: &TFMessage, info: &MessageInfo) -> Value {
    let transforms: Vec<Value> = m
        .transforms
        .iter()
        .map(|t| {
            let (v, q) = (&t.transform.translation, &t.transform.rotation);
            json!({
                "parent": t.header.frame_id,
                "child": t.child_frame_id,
                "stamp": stamp(&t.header.stamp),
                "translation": {"x": v.x, "y": v.y, "z": v.z},
                "rotation": {"x": q.x, "y": q.y, "z": q.z, "w": q.w},
            })
        })
        .collect();
    json!({
        "event": "tf",
        "static": is_static,
        "transforms": transforms,
        "attachment": attachment(info),
    })
}

pub fn diagnostics(m: &DiagnosticArray, info: &MessageInfo) -> Value {
    let status: Vec<Value> = m
        .status
        .iter()
        .map(|s| {
            let values: Map<String, Value> = s
                .values
                .iter()
                .map(|kv| (kv.key.clone(), Value::from(kv.value.clone())))
                .collect();
            json!({
                "level": s.level,
                "name": s.name,
                "message": s.message,
                "hardware_id": s.hardware_id,
                "values": values,
            })
        })
        .collect();
    json!({
        "event": "diagnostics",
        "stamp": stamp(&m.header.stamp),
        "status": status,
        "attachment": attachment(info),
    })
}

fn kind_name(kind: EntityKind) -> &'static str {
    match kind {
        EntityKind::Node => "node",
        EntityKind::Publisher => "publisher",
        EntityKind::Subscription => "subscription",
        EntityKind::Service => "service",
        EntityKind::Client => "client",
    }
}

fn qos_json(q: &QosProfile) -> Value {
    json!({
        "reliability": q.reliability,
        "durability": q.durability,
        "history": q.history,
        "depth": q.depth,
        "deadline": [q.deadline.sec, q.deadline.nsec],
        "lifespan": [q.lifespan.sec, q.lifespan.nsec],
        "liveliness": q.liveliness,
        "liveliness_lease_duration":
            [q.liveliness_lease_duration.sec, q.liveliness_lease_duration.nsec],
    })
}

/// A `token` event for a parsable `@ros2_lv` key, else `token_unparsed` with the reason.
pub fn token(key: &str, alive: bool, qos_defaults: &QosProfile) -> Value {
    let Some(e) = Entity::parse(key, qos_defaults) else {
        return json!({
            "event": "token_unparsed",
            "key": key,
            "alive": alive,
            "error": why_unparsed(key, qos_defaults),
        });
    };
    let mut entity = json!({
        "kind": kind_name(e.kind),
        "kind_code": e.kind.as_str(),
        "domain": e.node.domain_id,
        "zid": e.zid,
        "node_id": e.nid,
        "entity_id": e.id,
        "enclave": e.node.enclave,
        "namespace": e.node.namespace,
        "node_name": e.node.name,
        "gid": Gid::from_liveliness_keyexpr(key).to_string(),
    });
    if let Some(t) = &e.topic {
        entity["name"] = t.name.clone().into();
        entity["type_name"] = t.type_name.clone().into();
        entity["type_hash"] = t.type_hash.clone().into();
        entity["qos"] = key.split('/').nth(12).unwrap_or_default().into();
        entity["qos_parsed"] = qos_json(&t.qos);
        entity["key"] = e.topic_keyexpr().into();
    }
    json!({"event": "token", "key": key, "entity": entity, "alive": alive})
}

/// Why [`Entity::parse`] refused `key`, for the `token_unparsed` event.
fn why_unparsed(key: &str, qos_defaults: &QosProfile) -> String {
    let parts: Vec<&str> = key.split('/').collect();
    let numeric = |i: usize, what: &str| -> Option<String> {
        parts
            .get(i)
            .filter(|p| p.parse::<u64>().is_err())
            .map(|p| format!("{what} {p:?} (component {i}) is not a number"))
    };
    if parts.first() != Some(&ADMIN_SPACE) || parts.len() < 9 {
        return format!(
            "expected {ADMIN_SPACE}/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<namespace>/<node>\
             [/<topic>/<type>/<hash>/<qos>], got {} components",
            parts.len()
        );
    }
    if !["NN", "MP", "MS", "SS", "SC"].contains(&parts[5]) {
        return format!("unknown entity kind {:?} (component 5)", parts[5]);
    }
    if let Some(e) = numeric(1, "domain")
        .or_else(|| numeric(3, "node id"))
        .or_else(|| numeric(4, "entity id"))
    {
        return e;
    }
    if parts[5] != "NN" && parts.len() < 13 {
        return format!(
            "a {} token needs 13 components (…/<topic>/<type>/<hash>/<qos>), got {}",
            parts[5],
            parts.len()
        );
    }
    if parts[5] != "NN" && QosProfile::from_keyexpr(parts[12], qos_defaults).is_none() {
        return format!("invalid QoS {:?} (component 12)", parts[12]);
    }
    "not an rmw_zenoh liveliness token".to_owned()
}
