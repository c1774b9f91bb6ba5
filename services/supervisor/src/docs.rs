//! The predicate table of `docs/supervisor.md`, generated from the registry
//! (`cybo_model::REGISTRY`); a test checks that the document matches.

use cybo_model::REGISTRY;

/// Marker lines around the generated table in `docs/supervisor.md`.
pub const TABLE_BEGIN: &str =
    "<!-- predicate-table:begin (generated from cybo_model::REGISTRY; see services/supervisor/src/docs.rs) -->";
pub const TABLE_END: &str = "<!-- predicate-table:end -->";

fn cell(s: &str) -> String {
    s.replace('|', "\\|")
}

/// The predicate table as Markdown.
pub fn predicate_table() -> String {
    let mut out = String::from(
        "| key | roles | value | φ (measure) | unit | boolean form holds when | noise widening | invariant |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    for s in REGISTRY {
        let roles: Vec<String> = s
            .roles
            .iter()
            .map(|r| {
                let hand = if r.kind == cybo_model::RoleKind::Hand { " (hand)" } else { "" };
                if r.required { format!("`{}`{hand}", r.name) } else { format!("`{}`?{hand}", r.name) }
            })
            .collect();
        let roles = if roles.is_empty() { "—".to_owned() } else { roles.join(", ") };
        let widen = if s.noise_sigmas > 0.0 { format!("+{}σ", s.noise_sigmas) } else { "—".to_owned() };
        out.push_str(&format!(
            "| `{}` | {} | {} | {} | {} | φ {} {} | {} | {} |\n",
            s.key,
            roles,
            s.value.describe(),
            cell(s.measure),
            cell(s.unit),
            s.default_op,
            s.default_threshold,
            widen,
            if s.invariant { "yes" } else { "no" },
        ));
    }
    out
}

/// The table with its marker lines, as it appears in the document.
pub fn predicate_section() -> String {
    format!("{TABLE_BEGIN}\n{}{TABLE_END}\n", predicate_table())
}
