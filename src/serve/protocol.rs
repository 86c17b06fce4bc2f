//! Wire formats: openpi observations/replies (msgpack-numpy) and the OpenVLA-style `POST /act`
//! JSON body. Everything here is pure: bytes in, a [`PolicyRequest`] or bytes out.

use super::closed_loop::{StepInput, StepReply};
use super::msgpack_numpy::{self as mn, NdArray};
use super::policy::{PolicyReply, PolicyRequest, ServerTiming};
use crate::data::image::{decode_rgb, Rgb8};
use crate::pipeline::observation::check_size;
use crate::{Error, Result};
use base64::Engine as _;
use rmpv::Value;

/// Keys of the camera image, first match wins (openpi LIBERO style first).
pub const IMAGE_KEYS: [&str; 2] = ["observation/image", "image"];
/// Longest `session` name accepted on `POST /act`.
pub const MAX_SESSION_NAME: usize = 256;
/// Keys of the instruction.
pub const PROMPT_KEYS: [&str; 3] = ["prompt", "instruction", "task_description"];
/// Longest instruction accepted, in characters (checked before tokenizing). T5 keeps the first
/// `text.max_length` tokens (226), a few hundred characters of English; the rest is cut anyway.
pub const MAX_INSTRUCTION_CHARS: usize = 2000;

/// Refuses an empty or over-long instruction (`key` names the field in the message).
pub fn check_instruction(key: &str, s: &str) -> Result<()> {
    if s.trim().is_empty() {
        return Err(Error::msg(format!(
            "`{key}` is empty: VideoVLA is conditioned on the instruction"
        )));
    }
    if s.chars().nth(MAX_INSTRUCTION_CHARS).is_some() {
        return Err(Error::msg(format!(
            "`{key}` is {} characters long; the limit is {MAX_INSTRUCTION_CHARS}",
            s.chars().count()
        )));
    }
    Ok(())
}

/// `[H, W, 3]` (or `[H, W, 4]`, alpha dropped; leading 1s squeezed) uint8 -> an RGB image.
pub fn image_from_ndarray(a: &NdArray) -> Result<Rgb8> {
    if !matches!(a.dtype.as_str(), "|u1" | "u1" | "<u1" | "=u1" | "uint8") {
        return Err(Error::msg(format!("image must be uint8 (numpy dtype |u1), found dtype {} (convert with np.asarray(img, dtype=np.uint8))", a.dtype)));
    }
    let mut shape: &[usize] = &a.shape;
    while shape.len() > 3 && shape[0] == 1 {
        shape = &shape[1..];
    }
    let (h, w, c) = match *shape {
        [h, w, c] if c == 3 || c == 4 => (h, w, c),
        _ => {
            return Err(Error::msg(format!(
                "image must have shape [H, W, 3] (HWC uint8), found {:?}",
                a.shape
            )))
        }
    };
    check_size(w as u32, h as u32).map_err(|m| Error::msg(format!("image: {m}")))?;
    let data = if c == 3 {
        a.data.clone()
    } else {
        a.data
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect()
    };
    Ok(Rgb8 {
        width: w,
        height: h,
        data,
    })
}

fn find<'a>(map: &'a [(Value, Value)], keys: &[&'static str]) -> Option<(&'static str, &'a Value)> {
    keys.iter()
        .find_map(|k| mn::map_get(map, k).map(|v| (*k, v)))
}

fn key_list(map: &[(Value, Value)]) -> String {
    map.iter()
        .map(|(k, _)| mn::as_text(k).unwrap_or_else(|| format!("{k}")))
        .collect::<Vec<_>>()
        .join(", ")
}

fn optional_uint(map: &[(Value, Value)], key: &str, max: u64) -> Result<Option<u64>> {
    match mn::map_get(map, key) {
        None | Some(Value::Nil) => Ok(None),
        Some(v) => match mn::as_i128(v) {
            Some(i) if (0..=max as i128).contains(&i) => Ok(Some(i as u64)),
            _ => Err(Error::msg(format!(
                "`{key}` must be an integer in 0..={max}, found {}",
                describe(v)
            ))),
        },
    }
}

fn describe(v: &Value) -> String {
    match v {
        Value::Integer(_) | Value::F32(_) | Value::F64(_) | Value::Boolean(_) => {
            format!("{} {v}", mn::type_name(v))
        }
        _ => mn::type_name(v).to_string(),
    }
}

/// Why `v` is not usable text: invalid UTF-8 (with the byte offset) or another type.
fn not_text(key: &str, v: &Value) -> Error {
    let bytes = match v {
        Value::String(s) => Some(s.as_bytes()),
        Value::Binary(b) => Some(b.as_slice()),
        _ => None,
    };
    match bytes.map(std::str::from_utf8) {
        Some(Err(e)) => Error::msg(format!(
            "`{key}` is not valid UTF-8 (invalid byte at offset {} of {})",
            e.valid_up_to(),
            bytes.map_or(0, <[u8]>::len)
        )),
        _ => Error::msg(format!("`{key}` must be a str, found {}", mn::type_name(v))),
    }
}

/// An openpi observation dict -> a request. Accepts `observation/image` (or `image`, or a nested
/// `observation: {image}`), `prompt` (or `instruction`), optional `robot_id`, `seed`, `unnorm_key`.
pub fn parse_observation(v: &Value) -> Result<PolicyRequest> {
    let map = v.as_map().ok_or_else(|| {
        Error::msg(format!(
            "observation must be a msgpack map (a dict), found {}",
            mn::type_name(v)
        ))
    })?;
    let nested = mn::map_get(map, "observation").and_then(Value::as_map);
    let (ikey, img) = find(map, &IMAGE_KEYS)
        .or_else(|| nested.and_then(|m| find(m, &["image"])))
        .ok_or_else(|| Error::msg(format!("observation has no image: expected key `observation/image` (or `image`) holding a uint8 [H, W, 3] array; keys present: [{}]", key_list(map))))?;
    let arr = mn::as_ndarray(img).ok_or_else(|| {
        Error::msg(format!(
            "`{ikey}` must be a numpy uint8 [H, W, 3] array (msgpack-numpy), found {}",
            mn::type_name(img)
        ))
    })??;
    let image = image_from_ndarray(&arr).map_err(|e| Error::msg(format!("`{ikey}`: {e}")))?;
    let (pkey, prompt) = find(map, &PROMPT_KEYS)
        .ok_or_else(|| Error::msg(format!("observation has no instruction: expected key `prompt` (or `instruction`) holding a str; keys present: [{}]", key_list(map))))?;
    let instruction = mn::as_text(prompt).ok_or_else(|| not_text(pkey, prompt))?;
    check_instruction(pkey, &instruction)?;
    let unnorm_key = match mn::map_get(map, "unnorm_key") {
        None | Some(Value::Nil) => None,
        Some(v) => Some(mn::as_text(v).ok_or_else(|| not_text("unnorm_key", v))?),
    };
    Ok(PolicyRequest {
        image,
        instruction,
        robot_id: optional_uint(map, "robot_id", u32::MAX as u64)?.map(|r| r as u32),
        seed: optional_uint(map, "seed", u64::MAX)?,
        unnorm_key,
    })
}

/// Decodes one binary websocket frame into a request.
pub fn decode_observation(bytes: &[u8]) -> Result<PolicyRequest> {
    parse_observation(&mn::decode(bytes)?)
}

/// The closed-loop keys a request may carry besides the observation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoopKeys {
    /// `reset`: start a new episode with this observation.
    pub reset: bool,
    /// `executed`: chunk mode, how many actions of the previous chunk were executed.
    pub executed: Option<usize>,
    /// `session` (`POST /act` only): names the episode state kept between HTTP requests.
    pub session: Option<String>,
}

impl LoopKeys {
    pub fn step_input(&self, instruction: &str) -> StepInput {
        StepInput {
            instruction: instruction.to_string(),
            reset: self.reset,
            executed: self.executed,
        }
    }
}

fn loop_keys(map: &[(Value, Value)]) -> Result<LoopKeys> {
    let reset = match mn::map_get(map, "reset") {
        None | Some(Value::Nil) => false,
        Some(Value::Boolean(b)) => *b,
        Some(v) => match mn::as_i128(v) {
            Some(0) => false,
            Some(1) => true,
            _ => {
                return Err(Error::msg(format!(
                    "`reset` must be a bool, found {}",
                    describe(v)
                )))
            }
        },
    };
    let executed = optional_uint(map, "executed", u32::MAX as u64)?.map(|n| n as usize);
    Ok(LoopKeys {
        reset,
        executed,
        session: None,
    })
}

/// Decodes one binary websocket frame into a request plus its closed-loop keys.
pub fn decode_step(bytes: &[u8]) -> Result<(PolicyRequest, LoopKeys)> {
    let v = mn::decode(bytes)?;
    let req = parse_observation(&v)?;
    let keys = loop_keys(v.as_map().map(Vec::as_slice).unwrap_or_default())?;
    Ok((req, keys))
}

/// The closed-loop reply frame: `actions` (unnormalised, `[K, 7]` in chunk mode, `[1, 7]`
/// otherwise), `robot_actions` (post-processed `[world_vector, rot_axangle, gripper]`, same
/// rows), `chunk` / `raw_actions` (the plan: unnormalised and model output, `[K, 7]`), `mode`,
/// `replanned`, `reset`, `step`, `queued`, `server_timing` (zeros when served from the queue).
pub fn encode_step_reply(r: &StepReply, robot: &str) -> Vec<u8> {
    let s = Value::from;
    let c = &r.chunk;
    let timing = if r.replanned {
        timing_value(c)
    } else {
        mn::from_json(&serde_json::to_value(ServerTiming::default()).unwrap_or_default())
    };
    mn::encode(&Value::Map(
        vec![
            (s("actions"), mn::f32_matrix(&r.actions)),
            (s("robot_actions"), mn::f32_matrix(&r.robot_actions)),
            (s("raw_actions"), mn::f32_matrix(&c.raw_actions)),
            (s("chunk"), mn::f32_matrix(&c.actions)),
            (s("mode"), s(r.mode)),
            (s("robot"), s(robot)),
            (s("replanned"), Value::Boolean(r.replanned)),
            (s("reset"), Value::Boolean(r.reset)),
            (s("step"), Value::from(r.step)),
            (s("queued"), Value::from(r.queued as u64)),
            (s("server_timing"), timing),
            (
                s("unnorm_key"),
                c.unnorm_key.as_deref().map_or(Value::Nil, Value::from),
            ),
            (s("seed"), Value::from(c.seed)),
            (s("robot_id"), Value::from(c.robot_id)),
        ]
        .into_iter()
        .chain(confidence_entries(c))
        .collect(),
    ))
}

/// `confidence` (a map of samples, confidence, action_spread, latent_spread) when the server
/// draws several chunks per request; absent otherwise, so the reply is unchanged.
fn confidence_entries(r: &PolicyReply) -> Option<(Value, Value)> {
    r.confidence.as_ref().map(|c| {
        (
            Value::from("confidence"),
            mn::from_json(&serde_json::to_value(c).unwrap_or_default()),
        )
    })
}

/// The `/act` JSON of a closed-loop reply (same keys as [`encode_step_reply`]).
pub fn act_step_reply(r: &StepReply, robot: &str, session: Option<&str>) -> serde_json::Value {
    let c = &r.chunk;
    let mut v = serde_json::json!({
        "actions": r.actions,
        "robot_actions": r.robot_actions,
        "raw_actions": c.raw_actions,
        "chunk": c.actions,
        "mode": r.mode,
        "robot": robot,
        "replanned": r.replanned,
        "reset": r.reset,
        "step": r.step,
        "queued": r.queued,
        "session": session,
        "unnorm_key": c.unnorm_key,
        "seed": c.seed,
        "robot_id": c.robot_id,
        "model_calls": if r.replanned { c.model_calls } else { 0 },
        "server_timing": if r.replanned { c.timing.clone() } else { ServerTiming::default() },
    });
    if let (Some(cf), Some(m)) = (&c.confidence, v.as_object_mut()) {
        m.insert(
            "confidence".into(),
            serde_json::to_value(cf).unwrap_or_default(),
        );
    }
    v
}

fn timing_value(r: &PolicyReply) -> Value {
    mn::from_json(&serde_json::to_value(&r.timing).unwrap_or_default())
}

/// The reply frame: `actions` and `raw_actions` as `<f4` [K, D] ndarrays plus `server_timing`.
pub fn encode_reply(r: &PolicyReply) -> Vec<u8> {
    let s = Value::from;
    mn::encode(&Value::Map(
        vec![
            (s("actions"), mn::f32_matrix(&r.actions)),
            (s("raw_actions"), mn::f32_matrix(&r.raw_actions)),
            (s("server_timing"), timing_value(r)),
            (
                s("unnorm_key"),
                r.unnorm_key.as_deref().map_or(Value::Nil, Value::from),
            ),
            (s("seed"), Value::from(r.seed)),
            (s("robot_id"), Value::from(r.robot_id)),
        ]
        .into_iter()
        .chain(confidence_entries(r))
        .collect(),
    ))
}

/// The metadata frame sent on connect.
pub fn encode_metadata(meta: &serde_json::Value) -> Vec<u8> {
    mn::encode(&mn::from_json(meta))
}

/// The image of a `/act` body: base64 PNG/JPEG (optionally a `data:` URL), json_numpy
/// `{"__numpy__": base64, "dtype": "|u1", "shape": [H, W, 3]}`, or a nested [H][W][3] list.
pub fn image_from_json(v: &serde_json::Value) -> Result<Rgb8> {
    use serde_json::Value as J;
    let b64 = |s: &str| {
        base64::engine::general_purpose::STANDARD
            .decode(s.trim())
            .map_err(|e| Error::msg(format!("`image` is not valid base64: {e}")))
    };
    match v {
        J::String(s) => {
            let s = s.split_once(";base64,").map_or(s.as_str(), |(_, d)| d);
            let img = decode_rgb(&b64(s)?)?;
            check_size(img.width as u32, img.height as u32).map_err(Error::msg)?;
            Ok(img)
        }
        J::Object(o) if o.contains_key("__numpy__") => {
            let data = b64(o["__numpy__"].as_str().ok_or_else(|| Error::msg("json_numpy `__numpy__` must be a base64 string"))?)?;
            let dtype = o.get("dtype").and_then(J::as_str).ok_or_else(|| Error::msg("json_numpy image needs a `dtype` string"))?;
            let shape: Vec<usize> = o
                .get("shape")
                .and_then(|s| serde_json::from_value(s.clone()).ok())
                .ok_or_else(|| Error::msg("json_numpy image needs `shape`: a list of non-negative ints"))?;
            let want = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).unwrap_or(usize::MAX);
            if want != data.len() {
                return Err(Error::msg(format!("json_numpy image of shape {shape:?} needs {want} bytes, found {}", data.len())));
            }
            image_from_ndarray(&NdArray { dtype: dtype.to_string(), shape, data })
        }
        J::Array(rows) => {
            let h = rows.len();
            let w = rows.first().and_then(J::as_array).map_or(0, Vec::len);
            check_size(w as u32, h as u32).map_err(|m| Error::msg(format!("`image`: {m}")))?;
            let mut data = Vec::with_capacity(h * w * 3);
            for (y, row) in rows.iter().enumerate() {
                let row = row.as_array().filter(|r| r.len() == w).ok_or_else(|| Error::msg(format!("`image` row {y} is not a list of {w} pixels")))?;
                for (x, px) in row.iter().enumerate() {
                    // RGBA pixels lose their alpha, as the websocket's [H, W, 4] arrays do.
                    let px = px.as_array().filter(|p| p.len() == 3 || p.len() == 4).ok_or_else(|| Error::msg(format!("`image`[{y}][{x}] is not an [r, g, b] (or [r, g, b, a]) pixel")))?;
                    for c in &px[..3] {
                        let c = c.as_u64().filter(|c| *c <= 255).ok_or_else(|| Error::msg(format!("`image`[{y}][{x}] holds {c}, not a uint8")))?;
                        data.push(c as u8);
                    }
                }
            }
            Ok(Rgb8 { width: w, height: h, data })
        }
        other => Err(Error::msg(format!(
            "`image` must be a base64 PNG/JPEG string, a json_numpy array or a nested [H][W][3] uint8 list, found {}",
            match other {
                J::Null => "null",
                J::Bool(_) => "a bool",
                J::Number(_) => "a number",
                _ => "an object",
            }
        ))),
    }
}

/// A `POST /act` JSON body -> a request.
pub fn parse_act(body: &[u8]) -> Result<PolicyRequest> {
    Ok(parse_act_step(body)?.0)
}

/// A `POST /act` JSON body -> a request plus its closed-loop keys (`reset`, `executed`,
/// `session`).
pub fn parse_act_step(body: &[u8]) -> Result<(PolicyRequest, LoopKeys)> {
    let v: serde_json::Value =
        serde_json::from_slice(body).map_err(|e| Error::msg(format!("body is not JSON: {e}")))?;
    let o = v.as_object().ok_or_else(|| {
        Error::msg("body must be a JSON object {\"image\": ..., \"instruction\": ...}")
    })?;
    let image = image_from_json(
        o.get("image")
            .ok_or_else(|| Error::msg("missing `image`"))?,
    )?;
    let instruction = PROMPT_KEYS
        .iter()
        .find_map(|k| o.get(*k))
        .ok_or_else(|| Error::msg("missing `instruction` (a string)"))?
        .as_str()
        .ok_or_else(|| Error::msg("`instruction` must be a string"))?
        .to_string();
    check_instruction("instruction", &instruction)?;
    let uint = |k: &str, max: u64| -> Result<Option<u64>> {
        match o.get(k) {
            None | Some(serde_json::Value::Null) => Ok(None),
            Some(x) => x.as_u64().filter(|x| *x <= max).map(Some).ok_or_else(|| {
                Error::msg(format!("`{k}` must be an integer in 0..={max}, found {x}"))
            }),
        }
    };
    let unnorm_key = match o.get("unnorm_key") {
        None | Some(serde_json::Value::Null) => None,
        Some(x) => Some(
            x.as_str()
                .ok_or_else(|| Error::msg("`unnorm_key` must be a string"))?
                .to_string(),
        ),
    };
    let reset = match o.get("reset") {
        None | Some(serde_json::Value::Null) => false,
        Some(serde_json::Value::Bool(b)) => *b,
        Some(x) => return Err(Error::msg(format!("`reset` must be a bool, found {x}"))),
    };
    let session = match o.get("session") {
        None | Some(serde_json::Value::Null) => None,
        Some(serde_json::Value::String(s)) if !s.is_empty() && s.len() <= MAX_SESSION_NAME => {
            Some(s.clone())
        }
        Some(x) => {
            return Err(Error::msg(format!(
            "`session` must be a non-empty string of at most {MAX_SESSION_NAME} bytes, found {x}"
        )))
        }
    };
    let keys = LoopKeys {
        reset,
        executed: uint("executed", u32::MAX as u64)?.map(|n| n as usize),
        session,
    };
    Ok((
        PolicyRequest {
            image,
            instruction,
            robot_id: uint("robot_id", u32::MAX as u64)?.map(|r| r as u32),
            seed: uint("seed", u64::MAX)?,
            unnorm_key,
        },
        keys,
    ))
}

/// The `/act` reply: `actions` [K][D] (robot units), `raw_actions`, `server_timing`, ...
pub fn act_reply(r: &PolicyReply) -> serde_json::Value {
    let mut v = serde_json::json!({
        "actions": r.actions,
        "raw_actions": r.raw_actions,
        "unnorm_key": r.unnorm_key,
        "seed": r.seed,
        "robot_id": r.robot_id,
        "model_calls": r.model_calls,
        "server_timing": r.timing,
    });
    if let (Some(cf), Some(m)) = (&r.confidence, v.as_object_mut()) {
        m.insert(
            "confidence".into(),
            serde_json::to_value(cf).unwrap_or_default(),
        );
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy_reply(confidence: Option<super::super::policy::Confidence>) -> PolicyReply {
        PolicyReply {
            actions: vec![vec![0.5; 7]; 2],
            raw_actions: vec![vec![0.1; 7]; 2],
            unnorm_key: None,
            action_order: Default::default(),
            seed: 1,
            robot_id: 7,
            model_calls: 4,
            timing: ServerTiming::default(),
            confidence,
        }
    }

    /// `confidence` appears in both reply formats exactly when the server drew several chunks.
    #[test]
    fn replies_carry_confidence_only_when_present() {
        let plain = policy_reply(None);
        assert!(act_reply(&plain).get("confidence").is_none());
        let v = mn::decode(&encode_reply(&plain)).unwrap();
        assert!(mn::map_get(v.as_map().unwrap(), "confidence").is_none());
        let c = super::super::policy::Confidence {
            samples: 3,
            confidence: 0.8,
            action_spread: 0.25,
            latent_spread: 0.5,
        };
        let with = policy_reply(Some(c));
        let j = act_reply(&with);
        assert_eq!(j["confidence"]["samples"], 3);
        assert_eq!(j["confidence"]["confidence"], 0.8);
        let v = mn::decode(&encode_reply(&with)).unwrap();
        let m = mn::map_get(v.as_map().unwrap(), "confidence").unwrap();
        let spread = mn::map_get(m.as_map().unwrap(), "action_spread").unwrap();
        assert_eq!(spread.as_f64(), Some(0.25));
        // The existing keys are unchanged.
        assert_eq!(j["model_calls"], 4);
        assert!(mn::map_get(v.as_map().unwrap(), "actions").is_some());
    }

    fn obs(entries: Vec<(&str, Value)>) -> Vec<u8> {
        mn::encode(&Value::Map(
            entries
                .into_iter()
                .map(|(k, v)| (Value::from(k), v))
                .collect(),
        ))
    }

    #[test]
    fn observations_parse_with_aliases() {
        let img = mn::ndarray_value("|u1", &[20, 30, 3], (0..1800).map(|i| i as u8).collect());
        let r = decode_observation(&obs(vec![
            ("image", img.clone()),
            ("instruction", Value::from("go")),
            ("seed", Value::from(5)),
        ]))
        .unwrap();
        assert_eq!(
            (r.image.width, r.image.height, r.seed, r.robot_id),
            (30, 20, Some(5), None)
        );
        assert_eq!(r.image.data[..4], [0, 1, 2, 3]);
        let r = decode_observation(&obs(vec![
            ("observation/image", img.clone()),
            ("prompt", Value::from("go")),
            ("robot_id", Value::from(2)),
        ]))
        .unwrap();
        assert_eq!(r.robot_id, Some(2));

        let e = decode_observation(&obs(vec![("prompt", Value::from("go"))]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("observation/image") && e.contains("prompt"),
            "{e}"
        );
        let f = mn::ndarray_value("<f4", &[20, 30, 3], vec![0; 7200]);
        let e = decode_observation(&obs(vec![("image", f), ("prompt", Value::from("go"))]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("uint8") && e.contains("<f4"), "{e}");
        let e = decode_observation(&obs(vec![("image", img.clone())]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no instruction"), "{e}");
        let e = decode_observation(&obs(vec![
            ("image", img),
            ("prompt", Value::from("go")),
            ("seed", Value::from(-1)),
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.contains("seed"), "{e}");
        assert!(decode_observation(b"\x93\x01").is_err());
    }

    #[test]
    fn closed_loop_keys_parse() {
        let img = mn::ndarray_value("|u1", &[20, 30, 3], vec![0; 1800]);
        let (_, k) = decode_step(&obs(vec![
            ("image", img.clone()),
            ("prompt", Value::from("go")),
            ("reset", Value::Boolean(true)),
            ("executed", Value::from(3)),
        ]))
        .unwrap();
        assert_eq!((k.reset, k.executed), (true, Some(3)));
        let (_, k) = decode_step(&obs(vec![
            ("image", img.clone()),
            ("prompt", Value::from("go")),
        ]))
        .unwrap();
        assert_eq!(k, LoopKeys::default());
        let e = decode_step(&obs(vec![
            ("image", img),
            ("prompt", Value::from("go")),
            ("reset", Value::from("yes")),
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.contains("reset"), "{e}");
        let rows: Vec<Vec<[u8; 3]>> = vec![vec![[1, 2, 3]; 16]; 16];
        let (_, k) = parse_act_step(
            serde_json::json!({"image": rows, "instruction": "go", "session": "ep1", "reset": true})
                .to_string()
                .as_bytes(),
        )
        .unwrap();
        assert_eq!((k.session.as_deref(), k.reset), (Some("ep1"), true));
        let e = parse_act_step(
            serde_json::json!({"image": rows, "instruction": "go", "session": 3})
                .to_string()
                .as_bytes(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("session"), "{e}");
    }

    #[test]
    fn bad_text_and_long_instructions_are_named() {
        let img = mn::ndarray_value("|u1", &[20, 30, 3], vec![0; 1800]);
        // A msgpack str `go\xff` (fixstr of 3 bytes): written as `go!`, then the byte swapped.
        let mut frame = obs(vec![("image", img.clone()), ("prompt", Value::from("go!"))]);
        let at = frame
            .windows(4)
            .position(|w| w == b"\xa3go!")
            .expect("the prompt bytes");
        frame[at + 3] = 0xff;
        let e = decode_observation(&frame).unwrap_err().to_string();
        assert!(
            e.contains("`prompt` is not valid UTF-8") && e.contains("offset 2 of 3"),
            "{e}"
        );
        let long = "x".repeat(MAX_INSTRUCTION_CHARS + 1);
        let e = decode_observation(&obs(vec![
            ("image", img.clone()),
            ("prompt", Value::from(long.as_str())),
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.contains("2001 characters") && e.contains("2000"), "{e}");
        let at_limit = "é".repeat(MAX_INSTRUCTION_CHARS);
        decode_observation(&obs(vec![
            ("image", img),
            ("prompt", Value::from(at_limit.as_str())),
        ]))
        .unwrap();
        let rows: Vec<Vec<[u8; 3]>> = vec![vec![[1, 2, 3]; 16]; 16];
        let e = parse_act(
            serde_json::json!({"image": rows, "instruction": long})
                .to_string()
                .as_bytes(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("2001 characters"), "{e}");
    }

    #[test]
    fn rgba_images_are_taken_alike_on_both_endpoints() {
        let rgba: Vec<u8> = (0..16 * 16).flat_map(|i| [i as u8, 2, 3, 255]).collect();
        let ws = decode_observation(&obs(vec![
            (
                "image",
                mn::ndarray_value("|u1", &[16, 16, 4], rgba.clone()),
            ),
            ("prompt", Value::from("go")),
        ]))
        .unwrap();
        let rows: Vec<Vec<[u8; 4]>> = rgba
            .chunks_exact(4 * 16)
            .map(|r| {
                r.chunks_exact(4)
                    .map(|p| [p[0], p[1], p[2], p[3]])
                    .collect()
            })
            .collect();
        let http = parse_act(
            serde_json::json!({"image": rows, "instruction": "go"})
                .to_string()
                .as_bytes(),
        )
        .unwrap();
        assert_eq!(ws.image, http.image);
        assert_eq!(http.image.data[3..6], [1, 2, 3]);
    }

    #[test]
    fn act_bodies_parse() {
        let rows: Vec<Vec<[u8; 3]>> = (0..16)
            .map(|y| (0..17).map(|x| [x as u8, y as u8, 7]).collect())
            .collect();
        let r = parse_act(
            serde_json::json!({"image": rows, "instruction": "go"})
                .to_string()
                .as_bytes(),
        )
        .unwrap();
        assert_eq!((r.image.width, r.image.height), (17, 16));
        assert_eq!(r.image.data[3..6], [1, 0, 7]);
        let raw: Vec<u8> = vec![9; 16 * 16 * 3];
        let b = base64::engine::general_purpose::STANDARD.encode(&raw);
        let j = serde_json::json!({"image": {"__numpy__": b, "dtype": "|u1", "shape": [16, 16, 3]}, "instruction": "go", "seed": 3});
        let r = parse_act(j.to_string().as_bytes()).unwrap();
        assert_eq!((r.image.data, r.seed), (raw, Some(3)));
        for (body, want) in [
            ("nope", "not JSON"),
            ("{\"instruction\": \"go\"}", "missing `image`"),
            ("{\"image\": \"!!!\", \"instruction\": \"go\"}", "base64"),
            (
                "{\"image\": [[[1,2,3]]], \"instruction\": \"go\"}",
                "at least 16",
            ),
        ] {
            let e = parse_act(body.as_bytes()).unwrap_err().to_string();
            assert!(e.contains(want), "{body}: {e}");
        }
    }
}
