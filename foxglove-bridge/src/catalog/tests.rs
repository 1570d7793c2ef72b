use super::*;
use proptest::prelude::*;
use protocol::JointId;
use protocol::agent_to_supervisor::{JointState, LoopTiming};
use protocol::faults::Faults;
use protocol::supervisor_to_agent::{Command, Setpoint, SupervisorCommand};
use serde_json::Value;

/// Every published kind, with one message each.
fn examples() -> Vec<(MessageKind, Vec<u8>)> {
    let j1: JointId = "J1".parse().unwrap();
    vec![
        (
            MessageKind::JointState,
            wire::encode(&JointState {
                joint: j1,
                seq: 7,
                timestamp_ns: 1_000,
                sensor_seq: 6,
                sensor_tick: 5,
                setpoint_seq: None,
                theta_l_rad: 0.25,
                tau_s_nm: 1.5,
                tau_s_hat_nm: 1.4,
                tau_s_dot_hat_nm_per_s: -3.0,
                tau_lg_hat_nm: 0.1,
                tau_l_d_nm: 2.0,
                tau_g_nm: -0.5,
                tau_m_nm: 4.0,
                faults_active: Faults::STALE_SENSOR,
                faults_latched: Faults::STALE_SENSOR | Faults::E_STOP,
                timing: LoopTiming::default(),
            })
            .unwrap(),
        ),
        (
            MessageKind::Setpoint,
            wire::encode(&Setpoint {
                joint: j1,
                seq: 1,
                timestamp_ns: 2,
                tau_l_d_nm: 0.5,
                tau_g_nm: 3.0,
                tau_s_d_dot_nm_per_s: Some(0.25),
                link_inertia_kg_m2: None,
            })
            .unwrap(),
        ),
        (
            MessageKind::SupervisorCommand,
            wire::encode(&SupervisorCommand {
                joint: None,
                seq: 3,
                timestamp_ns: 4,
                command: Command::EStop,
            })
            .unwrap(),
        ),
    ]
}

/// Checks `value` against the part of JSON Schema the schemas use (type, properties,
/// required, items, enum), naming the first mismatch.
fn conforms(schema: &Value, value: &Value, path: &str) -> Result<(), String> {
    if let Some(t) = schema.get("type").and_then(Value::as_str) {
        let ok = match t {
            "object" => value.is_object(),
            "array" => value.is_array(),
            "string" => value.is_string(),
            "integer" => value.is_u64() || value.is_i64(),
            "number" => value.is_number(),
            "boolean" => value.is_boolean(),
            "null" => value.is_null(),
            _ => false,
        };
        // A field the schema makes plain may be null (an absent optional).
        if !ok && !value.is_null() {
            return Err(format!("{path}: {value} is not {t}"));
        }
    }
    if let Some(options) = schema.get("enum").and_then(Value::as_array)
        && !options.contains(value)
    {
        return Err(format!("{path}: {value} is not one of {options:?}"));
    }
    if let (Some(props), Some(obj)) = (
        schema.get("properties").and_then(Value::as_object),
        value.as_object(),
    ) {
        for (k, v) in obj {
            let sub = props
                .get(k)
                .ok_or_else(|| format!("{path}.{k}: not in the schema"))?;
            conforms(sub, v, &format!("{path}.{k}"))?;
        }
        for r in schema
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            let r = r.as_str().unwrap();
            if !obj.contains_key(r) {
                return Err(format!("{path}.{r}: required and missing"));
            }
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), value.as_array()) {
        for (i, v) in arr.iter().enumerate() {
            conforms(items, v, &format!("{path}[{i}]"))?;
        }
    }
    Ok(())
}

/// Every field of every schema has one plain type: no type lists, no references.
fn plain(schema: &Value, path: &str) -> Result<(), String> {
    match schema {
        Value::Object(map) => {
            if map.get("type").is_some_and(Value::is_array) {
                return Err(format!("{path}: a list of types"));
            }
            for bad in ["$ref", "anyOf", "oneOf", "allOf"] {
                if map.contains_key(bad) {
                    return Err(format!("{path}: {bad}"));
                }
            }
            map.iter()
                .try_for_each(|(k, v)| plain(v, &format!("{path}.{k}")))
        }
        Value::Array(items) => items.iter().try_for_each(|v| plain(v, path)),
        _ => Ok(()),
    }
}

#[test]
fn every_published_kind_has_a_plain_schema_its_json_conforms_to() {
    for (kind, bytes) in examples() {
        let c = convert("rehabexos/J1/x", &bytes).unwrap();
        assert_eq!(c.kind, Some(kind));
        let spec = spec_of("rehabexos/J1/x", c.kind);
        assert_eq!(spec.kind, Some(kind));
        let schema_text = spec.schema.as_ref().unwrap();
        assert_eq!(schema_text.name, format!("rehabexos.{}", kind.name()));
        let schema: Value = serde_json::from_slice(&schema_text.data).unwrap();
        plain(&schema, kind.name()).unwrap();
        let value: Value = serde_json::from_slice(&c.json).unwrap();
        conforms(&schema, &value, kind.name()).unwrap();
    }
    for kind in [
        MessageKind::SensorSample,
        MessageKind::MotorCommand,
        MessageKind::JointTruth,
        MessageKind::SupervisorTick,
        MessageKind::InteractionSample,
    ] {
        let schema: Value = serde_json::from_slice(&schema_of(kind).data).unwrap();
        plain(&schema, kind.name()).unwrap();
        assert!(schema["properties"]["seq"].is_object(), "{kind}: {schema}");
    }
}

#[test]
fn the_schema_checker_can_fail() {
    let (_, bytes) = &examples()[0];
    let c = convert("k", bytes).unwrap();
    let schema: Value = serde_json::from_slice(&spec_of("k", c.kind).schema.unwrap().data).unwrap();
    let mut value: Value = serde_json::from_slice(&c.json).unwrap();
    value["tau_s_nm"] = Value::String("x".into());
    assert!(conforms(&schema, &value, "s").is_err());
    value["tau_s_nm"] = 1.0.into();
    value["faults_latched"] = serde_json::json!(["NoSuchFault"]);
    assert!(conforms(&schema, &value, "s").is_err());
    value.as_object_mut().unwrap().remove("faults_latched");
    assert!(
        conforms(&schema, &value, "s")
            .unwrap_err()
            .contains("required")
    );
}

#[test]
fn json_documents_are_kept_as_they_are_and_garbage_is_named() {
    let doc = br#"{"mode":"Running","time_s":1.5}"#;
    let c = convert("rehabexos/supervisor/status", doc).unwrap();
    assert_eq!(c.json, doc);
    let spec = spec_of("rehabexos/supervisor/status", c.kind);
    assert!(spec.schema.is_none() && spec.kind.is_none());
    assert_eq!(spec.metadata[META_WIRE], WIRE_JSON);
    assert_eq!(spec.topic, "/rehabexos/supervisor/status");
    assert_eq!(key_of(&spec.topic), "rehabexos/supervisor/status");

    let err = convert("rehabexos/J1/state", b"\xff\x00garbage").unwrap_err();
    assert!(err.to_string().contains("rehabexos/J1/state"), "{err}");
    let (_, bytes) = &examples()[0];
    let err = convert("rehabexos/J1/state", &bytes[..bytes.len() - 3]).unwrap_err();
    assert!(
        matches!(
            err,
            PayloadError::BadWire {
                kind: MessageKind::JointState,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn replay_rejects_a_foreign_schema_and_bad_json_by_name() {
    assert_eq!(
        kind_of_schema("rehabexos.JointState"),
        Some(MessageKind::JointState)
    );
    assert_eq!(kind_of_schema("foxglove.Log"), None);
    assert_eq!(kind_of_schema("rehabexos.Nothing"), None);
    let err = to_wire(MessageKind::Setpoint, br#"{"joint":"J99"}"#).unwrap_err();
    assert!(
        matches!(
            err,
            ReplayError::Json {
                kind: MessageKind::Setpoint,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("J99"), "{err}");
    let err = to_wire(MessageKind::Setpoint, br#"{"joint":"J1","seq":1,"timestamp_ns":2,"tau_l_d_nm":1e400,"tau_g_nm":0,"tau_s_d_dot_nm_per_s":null}"#).unwrap_err();
    // A number out of range is refused by the JSON reader, naming the kind.
    assert!(
        matches!(
            err,
            ReplayError::Json {
                kind: MessageKind::Setpoint,
                ..
            }
        ),
        "{err}"
    );
}

proptest! {
    /// A state report's JSON goes back to the very bytes it came from.
    #[test]
    fn json_goes_back_to_the_same_wire_bytes(
        seq in any::<u64>(),
        tick in any::<u64>(),
        setpoint_seq in proptest::option::of(any::<u64>()),
        torques in proptest::array::uniform8(-1e6f64..1e6),
        bits in 0u32..(1 << Faults::NAMED.len()),
    ) {
        let state = JointState {
            joint: "J4".parse().unwrap(),
            seq,
            timestamp_ns: tick.wrapping_mul(3),
            sensor_seq: tick,
            sensor_tick: tick,
            setpoint_seq,
            theta_l_rad: torques[0] * 1e-6,
            tau_s_nm: torques[1],
            tau_s_hat_nm: torques[2],
            tau_s_dot_hat_nm_per_s: torques[3],
            tau_lg_hat_nm: torques[4],
            tau_l_d_nm: torques[5],
            tau_g_nm: torques[6],
            tau_m_nm: torques[7],
            faults_active: Faults::from_bits_retain(bits),
            faults_latched: Faults::from_bits_retain(bits >> 1),
            timing: LoopTiming { period_jitter_p99_us: torques[0].abs(), period_jitter_max_us: 1.0, late_count: 2, missed_count: 3 },
        };
        let bytes = wire::encode(&state).unwrap();
        let c = convert("rehabexos/J4/state", &bytes).unwrap();
        prop_assert_eq!(to_wire(MessageKind::JointState, &c.json).unwrap(), bytes);
    }
}
