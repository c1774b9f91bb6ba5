//! JSON Schema of the plan, for structured output of LLM backends.
//!
//! [`plan_json_schema`] is the schema schemars derives from the domain types.
//! [`plan_json_schema_strict`] rewrites it for OpenAI-style strict mode:
//! every object closed (`additionalProperties: false`), every property listed
//! in `required`, optional ones made nullable, and the free-form `args` map
//! replaced by an object with every role of the registry as a nullable
//! string (the parser drops the nulls).

use serde_json::{Map, Value, json};

use crate::plan::Plan;
use crate::predicate::REGISTRY;

/// The plan's JSON Schema (draft 2020-12), as derived.
pub fn plan_json_schema() -> Value {
    let schema = schemars::schema_for!(Plan);
    schema.to_value()
}

/// Every role name used by the registry, sorted.
pub fn all_roles() -> Vec<&'static str> {
    let mut roles: Vec<&'static str> = REGISTRY.iter().flat_map(|s| s.roles.iter().map(|r| r.name)).collect();
    roles.sort_unstable();
    roles.dedup();
    roles
}

/// The plan schema in strict structured-output form.
pub fn plan_json_schema_strict() -> Value {
    let mut v = plan_json_schema();
    if let Some(obj) = v.as_object_mut() {
        obj.remove("$schema");
    }
    strictify(&mut v);
    v
}

fn strictify(v: &mut Value) {
    match v {
        Value::Object(obj) => {
            // The args map: additionalProperties of type string.
            let is_string_map = obj.get("type") == Some(&json!("object"))
                && obj.get("additionalProperties").is_some_and(|a| a.get("type") == Some(&json!("string")))
                && !obj.contains_key("properties");
            if is_string_map {
                let mut props = Map::new();
                for r in all_roles() {
                    props.insert(r.to_owned(), json!({"type": ["string", "null"]}));
                }
                let required: Vec<Value> = all_roles().into_iter().map(|r| json!(r)).collect();
                obj.insert("properties".into(), Value::Object(props));
                obj.insert("required".into(), Value::Array(required));
                obj.insert("additionalProperties".into(), json!(false));
                return;
            }
            if obj.get("type") == Some(&json!("object"))
                && let Some(Value::Object(props)) = obj.get("properties").cloned()
            {
                let required: Vec<String> = obj
                    .get("required")
                    .and_then(Value::as_array)
                    .map(|a| a.iter().filter_map(|s| s.as_str().map(str::to_owned)).collect())
                    .unwrap_or_default();
                let mut new_props = Map::new();
                for (name, mut schema) in props {
                    if !required.contains(&name) {
                        make_nullable(&mut schema);
                    }
                    new_props.insert(name, schema);
                }
                let all: Vec<Value> = new_props.keys().map(|k| json!(k)).collect();
                obj.insert("properties".into(), Value::Object(new_props));
                obj.insert("required".into(), Value::Array(all));
                obj.insert("additionalProperties".into(), json!(false));
            }
            // Defaults and formats are not part of strict mode.
            obj.remove("default");
            obj.remove("format");
            for (_, child) in obj.iter_mut() {
                strictify(child);
            }
        }
        Value::Array(items) => items.iter_mut().for_each(strictify),
        _ => {}
    }
}

fn make_nullable(schema: &mut Value) {
    let Some(obj) = schema.as_object_mut() else {
        return;
    };
    match obj.get_mut("type") {
        Some(Value::String(t)) => {
            let t = t.clone();
            if t != "null" {
                obj.insert("type".into(), json!([t, "null"]));
            }
        }
        Some(Value::Array(ts)) => {
            if !ts.contains(&json!("null")) {
                ts.push(json!("null"));
            }
        }
        _ => {
            // A $ref or a combinator: wrap it.
            let inner = Value::Object(std::mem::take(obj));
            obj.insert("anyOf".into(), json!([inner, {"type": "null"}]));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walk<'a>(v: &'a Value, out: &mut Vec<&'a Map<String, Value>>) {
        match v {
            Value::Object(o) => {
                if o.get("type") == Some(&json!("object")) {
                    out.push(o);
                }
                o.values().for_each(|c| walk(c, out));
            }
            Value::Array(a) => a.iter().for_each(|c| walk(c, out)),
            _ => {}
        }
    }

    #[test]
    fn strict_schema_closes_every_object_and_requires_every_property() {
        let s = plan_json_schema_strict();
        let mut objects = Vec::new();
        walk(&s, &mut objects);
        assert!(objects.len() >= 8, "found {} objects", objects.len());
        for o in objects {
            assert_eq!(o.get("additionalProperties"), Some(&json!(false)), "{o:?}");
            let props = o.get("properties").and_then(Value::as_object).map(|p| p.len()).unwrap_or(0);
            let req = o.get("required").and_then(Value::as_array).map(|r| r.len()).unwrap_or(0);
            assert_eq!(props, req, "{o:?}");
        }
    }

    #[test]
    fn derived_schema_names_the_paper_fields() {
        let s = plan_json_schema().to_string();
        for f in ["task_id", "subtask_id", "success_conditions", "stable_frames", "use_upper_body_mpc", "max_retry"] {
            assert!(s.contains(f), "{f}");
        }
    }
}
