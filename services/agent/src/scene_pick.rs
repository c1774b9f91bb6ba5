//! Which built-in simulation scene fits an instruction: `cybo run` uses it
//! when no `--scene` is given, and the runner when a task submitted to the
//! simulated body names no `options.scene` (unless it asks to keep the
//! bridge's current scene, `options.keep_scene`).
//!
//! The agent does not depend on the simulator, so [`BUILTIN_SCENES`] copies
//! the built-in scenes' names and default instructions (`cybo-sim`'s
//! `scenes/*.toml`); a test of the `cybo` CLI, which links both, checks that
//! the copy matches the simulator.

use cybo_runtime::config::BridgeBackend;

/// The simulator's built-in scenes, in its order: name (what the sim
/// bridge's `Reset` accepts) and default instruction.
pub const BUILTIN_SCENES: &[(&str, &str)] = &[
    ("fetch-bottle", "Fetch the bottle from the table"),
    ("deliver-basket", "Take the basket to the other table"),
    ("grasp-bottle", "Grasp the bottle"),
    ("place-basket", "Put the bottle in the basket"),
    ("place-coffee", "Put the coffee on the coffee table"),
    ("tidy-desk", "Help me tidy up the desk"),
    ("tabletop-sorting", "Sort the things on the table: fruit into the basket, drinks onto the tray"),
    ("bring-me-a-drink", "I'm in a bad mood, bring me a drink"),
];

/// Words that carry no meaning for picking a scene.
const STOPWORDS: &[&str] = &[
    "a", "an", "the", "me", "my", "i", "im", "i'm", "up", "help", "please", "to", "in", "on", "into", "and", "then",
    "of", "it", "can", "you", "could", "would", "some", "for", "by", "am",
];

/// The content words of `s`: lowercase, stopwords dropped, a plural `s`
/// taken off words longer than three letters.
fn tokens(s: &str) -> Vec<String> {
    s.split(|c: char| !c.is_alphanumeric() && c != '\'')
        .map(|t| t.trim_matches('\'').to_lowercase())
        .filter(|t| !t.is_empty() && !STOPWORDS.contains(&t.as_str()))
        .map(|t| t.strip_suffix('s').filter(|s| s.len() > 3).map(str::to_owned).unwrap_or(t))
        .collect()
}

/// Picks the scene of `scenes` (name, default instruction) that fits an
/// instruction best: the most content words shared with the scene's name
/// and default instruction; ties go to the scene with fewer words, then to
/// the first. `None` when no scene shares a word.
pub fn pick_scene<N: AsRef<str>, I: AsRef<str>>(instruction: &str, scenes: &[(N, I)]) -> Option<String> {
    let want = tokens(instruction);
    let mut best: Option<(usize, usize, &str)> = None;
    for (name, default_instruction) in scenes {
        let name = name.as_ref();
        let mut have = tokens(&name.replace('-', " "));
        have.extend(tokens(default_instruction.as_ref()));
        let score = want.iter().filter(|w| have.contains(w)).count();
        // Ties go to the scene with fewer extra words (the closer fit).
        let extra = have.len();
        let better = match best {
            None => score > 0,
            Some((s, e, _)) => score > s || (score == s && extra < e),
        };
        if better && score > 0 {
            best = Some((score, extra, name));
        }
    }
    best.map(|(_, _, n)| n.to_owned())
}

/// The built-in scene that fits `instruction` ([`pick_scene`] over
/// [`BUILTIN_SCENES`]).
pub fn pick_builtin(instruction: &str) -> Option<String> {
    pick_scene(instruction, BUILTIN_SCENES)
}

/// The scene a submitted task runs on, from [`choose`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SceneChoice {
    /// The task names its scene.
    Given,
    /// The simulated body, no scene named: the built-in scene that fits.
    Picked(String),
    /// The simulated body, no scene named, none fits: the bridge's current scene runs.
    NoneFits,
    /// The simulated body, `keep_scene` asked for: nothing is picked, the
    /// bridge's current scene runs as it is.
    Kept,
    /// A real body (`g1`) loads no scene.
    RealBody,
}

/// The scene of a task submitted with `scene` and `keep_scene` (its
/// `options.scene` and `options.keep_scene`) to a bridge whose backend is
/// `backend` (the config's `bridge.backend`): the one named, else on `sim`
/// the bridge's current scene when `keep_scene` asks for it, else the
/// built-in scene that fits `instruction`. The runner's validation refuses
/// `keep_scene` together with a scene; should both come, the named scene wins.
pub fn choose(backend: BridgeBackend, instruction: &str, scene: Option<&str>, keep_scene: bool) -> SceneChoice {
    if scene.is_some() {
        return SceneChoice::Given;
    }
    match backend {
        BridgeBackend::G1 => SceneChoice::RealBody,
        BridgeBackend::Sim if keep_scene => SceneChoice::Kept,
        BridgeBackend::Sim => pick_builtin(instruction).map_or(SceneChoice::NoneFits, SceneChoice::Picked),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenes() -> Vec<(String, String)> {
        [
            ("fetch-bottle", "Fetch the bottle from the table"),
            ("deliver-basket", "Deliver the basket to the table"),
            ("grasp-bottle", "Grasp the bottle"),
            ("place-basket", "Place the basket on the table"),
            ("place-coffee", "Place the coffee on the table"),
            ("tidy-desk", "Help me tidy up the desk"),
            ("tabletop-sorting", "Sort the objects into the containers by category"),
            ("bring-me-a-drink", "I'm in a bad mood, bring me a drink"),
        ]
        .into_iter()
        .map(|(a, b)| (a.to_owned(), b.to_owned()))
        .collect()
    }

    #[test]
    fn picks_the_scene_that_fits() {
        let s = scenes();
        for (instruction, want) in [
            ("Help me tidy up the desk", "tidy-desk"),
            ("please tidy the desk", "tidy-desk"),
            ("I'm thirsty, bring me a drink", "bring-me-a-drink"),
            ("sort the objects by category", "tabletop-sorting"),
            ("grasp the bottle", "grasp-bottle"),
            ("place the coffee on the table", "place-coffee"),
            ("deliver the basket to the table", "deliver-basket"),
        ] {
            assert_eq!(pick_scene(instruction, &s).as_deref(), Some(want), "{instruction}");
        }
        assert_eq!(pick_scene("juggle three flaming torches", &s), None);
    }

    #[test]
    fn the_builtin_scenes_answer_their_own_instructions() {
        for (name, instruction) in BUILTIN_SCENES {
            assert_eq!(pick_builtin(instruction).as_deref(), Some(*name), "{instruction}");
        }
        for (instruction, want) in [
            ("Help me tidy up the desk.", Some("tidy-desk")),
            ("tidy the desk", Some("tidy-desk")),
            ("I'm thirsty, bring me a drink", Some("bring-me-a-drink")),
            ("Sort the fruit and the drinks", Some("tabletop-sorting")),
            ("put the coffee on the table", Some("place-coffee")),
            ("juggle three flaming torches", None),
            ("", None),
            ("the a an please", None),
        ] {
            assert_eq!(pick_builtin(instruction).as_deref(), want, "{instruction:?}");
        }
    }

    #[test]
    fn a_task_without_a_scene_gets_the_one_that_fits_on_the_simulated_body_only() {
        let tidy = "Help me tidy up the desk";
        assert_eq!(choose(BridgeBackend::Sim, tidy, None, false), SceneChoice::Picked("tidy-desk".to_owned()));
        assert_eq!(choose(BridgeBackend::Sim, tidy, Some("grasp-bottle"), false), SceneChoice::Given);
        assert_eq!(choose(BridgeBackend::Sim, "juggle three flaming torches", None, false), SceneChoice::NoneFits);
        assert_eq!(choose(BridgeBackend::G1, tidy, None, false), SceneChoice::RealBody);
        assert_eq!(choose(BridgeBackend::G1, tidy, Some("tidy-desk"), false), SceneChoice::Given);
    }

    #[test]
    fn keep_scene_picks_nothing_even_when_a_scene_fits() {
        let tidy = "Help me tidy up the desk";
        assert_eq!(choose(BridgeBackend::Sim, tidy, None, true), SceneChoice::Kept);
        assert_eq!(choose(BridgeBackend::Sim, "juggle three flaming torches", None, true), SceneChoice::Kept);
        // A real body loads no scene either way.
        assert_eq!(choose(BridgeBackend::G1, tidy, None, true), SceneChoice::RealBody);
        // Validation refuses the pair; the named scene would win.
        assert_eq!(choose(BridgeBackend::Sim, tidy, Some("grasp-bottle"), true), SceneChoice::Given);
    }

    #[test]
    fn tokens_drop_stopwords_and_plurals() {
        assert_eq!(tokens("Help me tidy up the desks, please!"), ["tidy", "desk"]);
        assert_eq!(tokens("I'm in a bad mood"), ["bad", "mood"]);
        // short words keep their s
        assert_eq!(tokens("bus gas"), ["bus", "gas"]);
    }
}
