//! Instruction → intents: a small, explicit grammar of English commands.
//!
//! The text is lower-cased, politeness is dropped ("please", "could you",
//! "help me"), it is split into clauses at sequence words ("and then",
//! "then", "after that", commas, full stops, and "and" before a verb), and
//! each clause is matched against the verb patterns below. Clauses that only
//! state a mood ("I'm in a bad mood") are context and are skipped when
//! another clause asks for something.

use crate::scene::{ATTRIBUTES, canonical, singular};

/// A noun phrase: "the red cup on the table".
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Np {
    /// The phrase without determiners and relations ("red cup").
    pub text: String,
    /// The head noun, singular ("cup").
    pub head: String,
    /// Colour/size/state words ("red").
    pub attributes: Vec<String>,
    /// "on the table" / "from the desk": the support's phrase.
    pub on: Option<Box<Np>>,
    /// "it", "them": the last object mentioned.
    pub pronoun: bool,
    /// "me", "us": the person speaking.
    pub speaker: bool,
    /// "the other table", "another tray": not the one the object is on.
    pub other: bool,
}

/// Where a place goes: into a container or onto a support.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Prep {
    Into,
    Onto,
    /// "to the table": decided by what the destination is.
    To,
}

/// One thing asked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Intent {
    /// Walk up to an object and pick it up.
    Fetch(Np),
    /// Walk up to an object and grasp it (no lift).
    Grasp(Np),
    /// Pick up an object (grasp and lift).
    Pick(Np),
    /// Fetch an object and hand it to the speaker.
    Bring(Np),
    /// Put an object into/onto a destination.
    Place { object: Np, prep: Prep, dest: Np, deliver: bool },
    /// Every clutter object on a support into a container.
    Tidy { support: Np, container: Option<Np> },
    /// Every loose object into the container of its category.
    Sort {
        /// The support whose objects are sorted.
        on: Option<Np>,
        /// Explicit rules "fruit into the basket": (what, container).
        rules: Vec<(Np, Np)>,
    },
    /// Look for an entity.
    Find(Np),
    /// Walk up to an entity.
    GoTo(Np),
}

/// Why an instruction does not parse.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ParseError(pub String);

const POLITE_PREFIXES: &[&str] = &[
    "please ",
    "kindly ",
    "could you please ",
    "could you ",
    "can you please ",
    "can you ",
    "would you please ",
    "would you ",
    "will you ",
    "i want you to ",
    "i'd like you to ",
    "i would like you to ",
    "i need you to ",
    "help me to ",
    "help me ",
    "robot ",
    "hey robot ",
    "hey ",
    "ok ",
    "okay ",
    "now ",
    "first ",
    "finally ",
    "go and ",
    "go ",
    "and ",
    "also ",
];

const VERBS: &[&str] = &[
    "bring",
    "get",
    "fetch",
    "give",
    "hand",
    "pass",
    "grab",
    "grasp",
    "grip",
    "hold",
    "pick",
    "take",
    "lift",
    "put",
    "place",
    "set",
    "drop",
    "move",
    "leave",
    "return",
    "deliver",
    "carry",
    "tidy",
    "clean",
    "clear",
    "declutter",
    "sort",
    "organize",
    "organise",
    "find",
    "locate",
    "look",
    "search",
    "walk",
    "approach",
    "come",
    "retrieve",
];

/// Lower-cases, unifies apostrophes and spacing, drops end punctuation.
pub(crate) fn normalise(instruction: &str) -> String {
    let s: String = instruction
        .to_lowercase()
        .chars()
        .map(|c| match c {
            '\u{2019}' | '\u{2018}' | '`' => '\'',
            '!' | '?' => '.',
            c if c.is_alphanumeric() || c == '\'' || c == ',' || c == '.' || c == ';' || c == ':' => c,
            _ => ' ',
        })
        .collect();
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The rules of a sort: "fruit into the basket, drinks onto the tray" →
/// (fruit, basket), (drink, tray).
fn sort_rules(list: &str) -> Result<Vec<(Np, Np)>, ParseError> {
    let mut out = Vec::new();
    for part in list.split([',', ';']).flat_map(|p| p.split(" and ")) {
        let part = part.trim();
        if part.is_empty() {
            continue;
        }
        match split_dest(part, &[" into ", " inside ", " onto ", " on top of ", " on ", " in ", " to "]) {
            (what, Some((_, dest))) if !what.is_empty() && !dest.is_empty() => out.push((np(&what), np(&dest))),
            _ => {
                return Err(ParseError(format!(
                    "sort rule {part:?} needs a kind and a container, e.g. \"fruit into the basket\""
                )));
            }
        }
    }
    Ok(out)
}

/// Splits into clauses at sequence words and punctuation.
pub(crate) fn clauses(norm: &str) -> Vec<String> {
    // "sort the things on the table: fruit into the basket, drinks onto the
    // tray": what follows a sort's colon is its list of rules, commas and all
    if let Some((head, tail)) = norm.split_once(':') {
        let mut out = clauses(head);
        let sorts = out.last().is_some_and(|c| matches!(c.split(' ').next(), Some("sort" | "organize" | "organise")));
        if sorts && let Some(last) = out.last_mut() {
            let rules = tail.replace(':', " ");
            last.push_str(" : ");
            last.push_str(rules.trim().trim_end_matches('.'));
            return out;
        }
        out.extend(clauses(&tail.replace(':', ",")));
        return out;
    }
    let mut s = format!(" {norm} ");
    for sep in [" and then ", " and after that ", " after that ", " afterwards ", " then "] {
        s = s.replace(sep, " | ");
    }
    for sep in [",", ";", ". "] {
        s = s.replace(sep, " | ");
    }
    let mut out = Vec::new();
    for part in s.split('|') {
        let part = part.trim().trim_end_matches('.').trim();
        if part.is_empty() {
            continue;
        }
        // "and" joins two commands when a verb follows it.
        let words: Vec<&str> = part.split(' ').collect();
        let mut cur: Vec<&str> = Vec::new();
        for (i, w) in words.iter().enumerate() {
            let next = words.get(i + 1).copied().unwrap_or("");
            if *w == "and" && !cur.is_empty() && VERBS.contains(&next) {
                out.push(cur.join(" "));
                cur.clear();
                continue;
            }
            cur.push(w);
        }
        if !cur.is_empty() {
            out.push(cur.join(" "));
        }
    }
    out.into_iter().map(|c| strip_polite(&c)).filter(|c| !c.is_empty() && c != "and").collect()
}

fn strip_polite(clause: &str) -> String {
    let mut c = format!("{} ", clause.trim());
    loop {
        let before = c.clone();
        for p in POLITE_PREFIXES {
            if let Some(rest) = c.strip_prefix(p) {
                c = rest.to_owned();
            }
        }
        for suffix in [" please ", " for me please ", " now ", " thanks ", " thank you "] {
            if let Some(rest) = c.strip_suffix(suffix) {
                c = format!("{rest} ");
            }
        }
        if c == before {
            break;
        }
    }
    c.trim().to_owned()
}

/// What a clause says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Clause {
    Intent(Intent),
    /// A mood or context statement, skipped when another clause acts.
    Context,
}

/// Parses one clause.
pub(crate) fn clause(c: &str) -> Result<Clause, ParseError> {
    let words: Vec<&str> = c.split(' ').collect();
    let first = words.first().copied().unwrap_or("");
    let rest = |n: usize| words.get(n..).map(|w| w.join(" ")).unwrap_or_default();

    // Statements about the speaker.
    for lead in ["i'm ", "i am ", "im ", "i feel ", "i'm feeling ", "i am feeling ", "i was "] {
        if let Some(state) = c.strip_prefix(lead) {
            let state = state.trim_start_matches("so ").trim_start_matches("very ").trim_start_matches("really ");
            if state.starts_with("thirsty") || state.starts_with("dehydrated") || state.starts_with("parched") {
                return Ok(Clause::Intent(Intent::Bring(np("drink"))));
            }
            return Ok(Clause::Context);
        }
    }
    for lead in [
        "can i have ",
        "could i have ",
        "can i get ",
        "could i get ",
        "i want ",
        "i'd like ",
        "i would like ",
        "i need ",
        "give me ",
    ] {
        if let Some(obj) = c.strip_prefix(lead) {
            let obj = obj.trim_end_matches(" please");
            if obj.starts_with("to ") {
                break;
            }
            return Ok(Clause::Intent(Intent::Bring(np(obj))));
        }
    }

    match first {
        "tidy" | "clean" | "clear" | "declutter" => {
            let mut t = rest(1);
            for p in ["up ", "off ", "away "] {
                if let Some(r) = t.strip_prefix(p) {
                    t = r.to_owned();
                }
            }
            let t = t.trim_end_matches(" up").trim_end_matches(" off");
            let t = t.strip_prefix("everything on ").or_else(|| t.strip_prefix("the things on ")).unwrap_or(t);
            let (support, container) = split_dest(t, &[" into ", " in ", " inside "]);
            if support.is_empty() {
                return Err(ParseError(format!("`{first}` needs a support, e.g. \"{first} up the desk\"")));
            }
            Ok(Clause::Intent(Intent::Tidy { support: np(&support), container: container.map(|(_, d)| np(&d)) }))
        }
        "sort" | "organize" | "organise" => {
            let t = rest(1);
            let (t, rules) = match t.split_once(" : ") {
                Some((main, list)) => (main.to_owned(), sort_rules(list)?),
                None => (t, Vec::new()),
            };
            let on = t
                .split_once(" on ")
                .or_else(|| t.split_once(" from "))
                .map(|(_, s)| s.split(" into ").next().unwrap_or(s).split(" in ").next().unwrap_or(s).to_owned())
                .map(|s| np(s.trim_end_matches(" by category").trim_end_matches(" by type")));
            if first != "sort"
                && !(t.contains("categor") || t.contains("container") || t.contains(" by type") || t.contains("bins"))
            {
                // "organize the desk" is a tidy.
                if !t.is_empty() {
                    return Ok(Clause::Intent(Intent::Tidy { support: np(&t), container: None }));
                }
            }
            Ok(Clause::Intent(Intent::Sort { on, rules }))
        }
        "bring" | "get" | "fetch" | "give" | "hand" | "pass" | "grab" | "retrieve" | "take" | "carry" | "deliver" => {
            let t = rest(1);
            // "bring me X", "get us X".
            for who in ["me ", "us "] {
                if let Some(obj) = t.strip_prefix(who) {
                    return Ok(Clause::Intent(Intent::Bring(np(obj))));
                }
            }
            // "bring X to me", "get X for me".
            for tail in [" to me", " for me", " to us", " for us", " over here", " here", " over"] {
                if let Some(obj) = t.strip_suffix(tail) {
                    return Ok(Clause::Intent(Intent::Bring(np(obj))));
                }
            }
            let (obj, dest) = split_dest(&t, &[" into ", " inside ", " onto ", " on top of ", " to ", " on ", " in "]);
            match dest {
                Some((prep, d)) if matches!(first, "bring" | "take" | "carry" | "deliver") => {
                    Ok(Clause::Intent(Intent::Place { object: np(&obj), prep, dest: np(&d), deliver: true }))
                }
                _ if first == "deliver" => {
                    Err(ParseError("`deliver` needs a destination, e.g. \"deliver the basket to the table\"".into()))
                }
                _ if obj.is_empty() => Err(ParseError(format!("`{first}` needs an object"))),
                _ => match first {
                    "grab" | "take" => Ok(Clause::Intent(Intent::Pick(np(&obj)))),
                    "give" | "hand" | "pass" | "bring" => Ok(Clause::Intent(Intent::Bring(np(&obj)))),
                    _ => Ok(Clause::Intent(Intent::Fetch(np(&obj)))),
                },
            }
        }
        "grasp" | "grip" | "hold" => {
            let obj = rest(1);
            if obj.is_empty() {
                return Err(ParseError(format!("`{first}` needs an object")));
            }
            Ok(Clause::Intent(Intent::Grasp(np(&obj))))
        }
        "pick" | "lift" => {
            let mut t = rest(1);
            if let Some(r) = t.strip_prefix("up ") {
                t = r.to_owned();
            }
            let t = t.strip_suffix(" up").unwrap_or(&t).to_owned();
            if t.is_empty() {
                return Err(ParseError(format!("`{first}` needs an object")));
            }
            Ok(Clause::Intent(Intent::Pick(np(&t))))
        }
        "put" | "place" | "set" | "drop" | "move" | "leave" | "return" | "stack" => {
            let mut t = rest(1);
            for p in ["down ", "back "] {
                if let Some(r) = t.strip_prefix(p) {
                    t = r.to_owned();
                }
            }
            let t = t.replace(" down ", " ").replace(" back ", " ");
            // "put everything on the desk into the box" is a tidy.
            for lead in
                ["everything on ", "all the objects on ", "all objects on ", "all the things on ", "the things on "]
            {
                if let Some(r) = t.strip_prefix(lead)
                    && let (support, Some((Prep::Into, container))) = split_dest(r, &[" into ", " in ", " inside "])
                {
                    return Ok(Clause::Intent(Intent::Tidy { support: np(&support), container: Some(np(&container)) }));
                }
            }
            let (obj, dest) =
                split_dest(&t, &[" into ", " inside ", " onto ", " on top of ", " on ", " in ", " to ", " at "]);
            match dest {
                Some((prep, d)) if !obj.is_empty() && !d.is_empty() => {
                    Ok(Clause::Intent(Intent::Place { object: np(&obj), prep, dest: np(&d), deliver: false }))
                }
                _ => Err(ParseError(format!(
                    "`{first}` needs an object and a destination, e.g. \"{first} the cup in the tray\""
                ))),
            }
        }
        "find" | "locate" | "look" | "search" => {
            let t = rest(1);
            let t = t.strip_prefix("for ").unwrap_or(&t);
            if t.is_empty() {
                return Err(ParseError(format!("`{first}` needs something to look for")));
            }
            Ok(Clause::Intent(Intent::Find(np(t))))
        }
        "walk" | "approach" | "come" | "navigate" => {
            let t = rest(1);
            let t = t.strip_prefix("to ").or_else(|| t.strip_prefix("over to ")).unwrap_or(&t);
            if t.is_empty() || t == "here" || t == "over here" || t == "over" {
                return Ok(Clause::Intent(Intent::GoTo(np("me"))));
            }
            Ok(Clause::Intent(Intent::GoTo(np(t))))
        }
        _ => {
            if let Some(t) = c.strip_prefix("to ") {
                return Ok(Clause::Intent(Intent::GoTo(np(t))));
            }
            Err(ParseError(format!("no supported command in \"{c}\"")))
        }
    }
}

/// Splits "X <prep> Y" at the first of `preps` found (leftmost match).
fn split_dest(t: &str, preps: &[&str]) -> (String, Option<(Prep, String)>) {
    let padded = format!(" {t} ");
    let mut best: Option<(usize, &str)> = None;
    for p in preps {
        if let Some(i) = padded.find(p)
            && best.is_none_or(|(j, q)| i < j || (i == j && p.len() > q.len()))
        {
            best = Some((i, p));
        }
    }
    match best {
        None => (t.trim().to_owned(), None),
        Some((i, p)) => {
            let obj = padded[..i].trim().to_owned();
            let dest = padded[i + p.len()..].trim().to_owned();
            let prep = match p.trim() {
                "into" | "inside" | "in" => Prep::Into,
                "onto" | "on" | "on top of" => Prep::Onto,
                _ => Prep::To,
            };
            (obj, Some((prep, dest)))
        }
    }
}

const DETERMINERS: &[&str] = &[
    "the", "a", "an", "some", "my", "this", "that", "your", "any", "one", "our", "his", "her", "their", "those",
    "these",
];

/// Parses a noun phrase.
pub(crate) fn np(text: &str) -> Np {
    let text = text.trim();
    let (main, on) = match [" on the ", " from the ", " on top of the ", " in the ", " on ", " from "]
        .iter()
        .filter_map(|p| text.find(p).map(|i| (i, *p)))
        .min_by_key(|(i, _)| *i)
    {
        Some((i, p)) => (&text[..i], Some(Box::new(np(&text[i + p.len()..])))),
        None => (text, None),
    };
    let all_words: Vec<&str> = main.split(' ').filter(|w| !w.is_empty() && !DETERMINERS.contains(w)).collect();
    let other = all_words.iter().any(|w| matches!(*w, "other" | "another"));
    let words: Vec<&str> = all_words.into_iter().filter(|w| !matches!(*w, "other" | "another")).collect();
    let joined = words.join(" ");
    let pronoun = matches!(joined.as_str(), "it" | "them" | "that one" | "this one");
    let speaker = matches!(joined.as_str(), "me" | "us" | "myself");
    // "something to drink", "a drink", "a beverage".
    let drinkish = ["something to drink", "anything to drink", "something cold", "refreshment", "refreshments"];
    if drinkish.contains(&joined.as_str()) {
        return Np {
            text: "drink".into(),
            head: "drink".into(),
            attributes: vec![],
            on,
            pronoun: false,
            speaker: false,
            other: false,
        };
    }
    let head_word = words.last().copied().unwrap_or("");
    let head = canonical(&singular(head_word));
    let attributes: Vec<String> = words
        .iter()
        .take(words.len().saturating_sub(1))
        .filter(|w| ATTRIBUTES.contains(w))
        .map(|w| (*w).to_owned())
        .collect();
    let mut phrase_words: Vec<String> = words.iter().map(|w| (*w).to_owned()).collect();
    if let Some(last) = phrase_words.last_mut() {
        *last = singular(last);
    }
    Np { text: phrase_words.join(" "), head, attributes, on, pronoun, speaker, other }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clauses_split_at_sequence_words() {
        let n = normalise("Please pick up the cup, and then put it in the tray. Then tidy up the desk!");
        assert_eq!(clauses(&n), vec!["pick up the cup", "put it in the tray", "tidy up the desk"]);
        let n = normalise("I'm in a bad mood, bring me a drink");
        assert_eq!(clauses(&n), vec!["i'm in a bad mood", "bring me a drink"]);
        let n = normalise("grab the bottle and bring it to me");
        assert_eq!(clauses(&n), vec!["grab the bottle", "bring it to me"]);
    }

    #[test]
    fn noun_phrases() {
        let p = np("the red coffee mugs on the desk");
        assert_eq!(p.head, "cup");
        assert_eq!(p.text, "red coffee mug");
        assert_eq!(p.attributes, vec!["red".to_owned()]);
        assert_eq!(p.on.map(|o| o.head), Some("desk".to_owned()));
        assert!(np("it").pronoun);
        assert_eq!(np("something to drink").head, "drink");
    }

    #[test]
    fn places_and_bring() -> Result<(), ParseError> {
        let c = clause("put the cup in the tray")?;
        assert!(matches!(c, Clause::Intent(Intent::Place { prep: Prep::Into, .. })));
        let c = clause("bring me a bottle")?;
        assert!(matches!(c, Clause::Intent(Intent::Bring(_))));
        let c = clause("deliver the basket to the table")?;
        assert!(matches!(c, Clause::Intent(Intent::Place { deliver: true, prep: Prep::To, .. })));
        assert!(clause("dance for me").is_err());
        Ok(())
    }
}
