//! `docs/supervisor.md` carries the predicate table generated from the
//! registry. `CYBO_UPDATE_DOCS=1 cargo test -p cybo-supervisor --test supervisor docs`
//! rewrites it.

use cybo_supervisor::docs::{TABLE_BEGIN, TABLE_END, predicate_section};

#[test]
fn supervisor_doc_matches_the_registry() -> anyhow::Result<()> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/supervisor.md");
    let text = std::fs::read_to_string(&path)?;
    let (Some(b), Some(e)) = (text.find(TABLE_BEGIN), text.find(TABLE_END)) else {
        anyhow::bail!("docs/supervisor.md lacks the table markers");
    };
    let current = &text[b..e + TABLE_END.len() + 1];
    let want = predicate_section();
    if current != want {
        if std::env::var_os("CYBO_UPDATE_DOCS").is_some() {
            std::fs::write(&path, format!("{}{}{}", &text[..b], want, &text[e + TABLE_END.len() + 1..]))?;
        } else {
            anyhow::bail!("the predicate table in docs/supervisor.md is out of date; rerun with CYBO_UPDATE_DOCS=1");
        }
    }
    Ok(())
}
