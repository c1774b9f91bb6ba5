//! The scene summary the planner expands instructions with, and the small
//! vocabulary of the rule planner (categories, synonyms, classes).

use cybo_model::validate::is_groundable_name;
use cybo_proto::v1 as pb;

/// One entity known so far.
#[derive(Debug, Clone, PartialEq)]
pub struct Entity {
    /// Its reference (`cup_1`).
    pub r#ref: String,
    /// Its category (`cup`).
    pub category: String,
    /// Its language descriptors (`"red cup"`).
    pub phrases: Vec<String>,
    /// The ref of what it rests on.
    pub support: Option<String>,
    /// An open container (tray, basket, bin).
    pub container: bool,
    /// The size of its grounded box (world extents x, y, z; m), if known.
    pub size: Option<[f64; 3]>,
}

impl Entity {
    /// The phrase to put in a plan: the first phrase, else the category.
    pub fn phrase(&self) -> String {
        self.phrases.first().cloned().unwrap_or_else(|| self.category.replace('_', " "))
    }

    /// Whether the robot can pick it up (not furniture, a person or a hand).
    pub fn is_movable(&self) -> bool {
        !is_furniture(&self.category) && !is_person(&self.category) && !is_fixture(&self.category)
    }

    /// Whether the entity is already held by a hand.
    pub fn held(&self) -> bool {
        self.support.as_deref().is_some_and(|s| cybo_model::predicate::HAND_REFS.contains(&s))
    }

    /// Every word of the category and the phrases, lower case.
    fn words(&self) -> Vec<String> {
        let mut w: Vec<String> = self.category.split('_').map(str::to_owned).collect();
        for p in &self.phrases {
            w.extend(
                p.to_lowercase().split(|c: char| !c.is_alphanumeric()).filter(|s| !s.is_empty()).map(str::to_owned),
            );
        }
        w
    }

    /// Whether the entity answers to the noun `head` (category, synonym or
    /// a phrase word, singular or plural).
    pub fn answers_to(&self, head: &str) -> bool {
        let head = singular(head);
        let cat = canonical(&head);
        canonical(&self.category) == cat || self.words().iter().any(|w| singular(w) == head || canonical(w) == cat)
    }

    /// Whether the entity's phrases mention `attr` (a colour or size word).
    pub fn has_attribute(&self, attr: &str) -> bool {
        self.words().iter().any(|w| w == attr)
    }
}

/// The scene summary: entities in the order the request lists them.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scene {
    pub entities: Vec<Entity>,
}

impl From<&pb::SceneSummary> for Scene {
    fn from(s: &pb::SceneSummary) -> Self {
        let entities = s
            .entities
            .iter()
            .filter(|e| !e.r#ref.trim().is_empty() || !e.category.trim().is_empty())
            .map(|e| Entity {
                r#ref: e.r#ref.trim().to_owned(),
                category: normalise_category(&e.category),
                phrases: e.phrases.iter().map(|p| p.trim().to_lowercase()).filter(|p| !p.is_empty()).collect(),
                support: e.support.as_ref().map(|s| s.trim().to_owned()).filter(|s| !s.is_empty()),
                container: e.container,
                size: e.size.as_ref().map(|v| [v.x, v.y, v.z]),
            })
            .collect();
        Scene { entities }
    }
}

/// Checks what a scene summary carries beyond names: each entity's `size`
/// is finite and not negative. The error names the field
/// (`scene.entities[2].size.y`).
pub fn validate_summary(s: &pb::SceneSummary) -> Result<(), String> {
    for (i, e) in s.entities.iter().enumerate() {
        let Some(v) = &e.size else { continue };
        for (axis, x) in [("x", v.x), ("y", v.y), ("z", v.z)] {
            if !x.is_finite() || x < 0.0 {
                return Err(format!("scene.entities[{i}].size.{axis} must be finite and >= 0 m, got {x}"));
            }
        }
    }
    Ok(())
}

impl Scene {
    /// The entity with this ref.
    pub fn get(&self, r: &str) -> Option<&Entity> {
        self.entities.iter().find(|e| e.r#ref == r)
    }

    /// Entities answering to `head`, filtered by `attributes` when that
    /// leaves any.
    pub fn find(&self, head: &str, attributes: &[String]) -> Vec<&Entity> {
        let all: Vec<&Entity> = self.entities.iter().filter(|e| e.answers_to(head)).collect();
        if attributes.is_empty() {
            return all;
        }
        let with: Vec<&Entity> =
            all.iter().copied().filter(|e| attributes.iter().all(|a| e.has_attribute(a))).collect();
        if with.is_empty() { all } else { with }
    }

    /// The first person.
    pub fn person(&self) -> Option<&Entity> {
        self.entities.iter().find(|e| is_person(&e.category))
    }

    /// Containers, in scene order.
    pub fn containers(&self) -> Vec<&Entity> {
        self.entities.iter().filter(|e| e.container).collect()
    }

    /// Movable, non-container objects resting on `support` that a tidy-up
    /// puts away (not [`LEFT_BY_TIDY`]), in scene order.
    pub fn clutter_on(&self, support: &str) -> Vec<&Entity> {
        self.entities
            .iter()
            .filter(|e| {
                e.support.as_deref() == Some(support) && e.is_movable() && !e.container && !left_by_tidy(&e.category)
            })
            .collect()
    }
}

/// Whether `r` can be written in a plan as a groundable name.
pub fn usable_ref(r: &str) -> bool {
    is_groundable_name(r)
}

/// `Paper Cup` → `paper_cup`.
pub fn normalise_category(c: &str) -> String {
    let s: String = c.trim().to_lowercase().chars().map(|ch| if ch.is_ascii_lowercase() { ch } else { '_' }).collect();
    let parts: Vec<&str> = s.split('_').filter(|p| !p.is_empty()).collect();
    parts.join("_")
}

/// Furniture: supports and places, never picked.
pub const FURNITURE: &[&str] = &[
    "table",
    "desk",
    "counter",
    "shelf",
    "cabinet",
    "floor",
    "chair",
    "sofa",
    "couch",
    "bench",
    "nightstand",
    "sink",
    "bed",
    "dresser",
    "countertop",
    "island",
];

/// Things that stand on furniture but are not tidied away.
pub const FIXTURES: &[&str] =
    &["lamp", "monitor", "screen", "computer", "laptop", "keyboard", "printer", "tv", "television", "plant", "clock"];

/// Whether `c` is a fixture (never picked by tidy or sort).
pub fn is_fixture(c: &str) -> bool {
    c.split('_').any(|w| FIXTURES.contains(&canonical(w).as_str()))
}

/// Things a tidy-up leaves where they lie: it puts the loose things into a
/// tray or basket, and a book belongs on the desk, not in the tray (put in
/// after the rest, it tipped what stood there out: tidy-desk seed 4). A sort
/// by class still takes them ("stationery into the box").
pub const LEFT_BY_TIDY: &[&str] = &["book", "notebook"];

/// Whether a tidy-up leaves things of category `c` where they lie.
pub fn left_by_tidy(c: &str) -> bool {
    c.split('_').any(|w| LEFT_BY_TIDY.contains(&canonical(w).as_str()))
}

/// Words for people.
pub const PEOPLE: &[&str] = &["person", "man", "woman", "human", "guest", "customer", "user", "people"];

/// Words that name a container.
pub const CONTAINER_WORDS: &[&str] =
    &["tray", "basket", "bin", "box", "bowl", "container", "crate", "bucket", "drawer", "tub", "organizer", "holder"];

/// Drinks, in order of preference when any drink will do.
pub const DRINKS: &[&str] =
    &["bottle", "can", "juice", "water", "soda", "coke", "cola", "milk", "coffee", "tea", "beer", "drink", "beverage"];

/// Whether `c` is furniture.
pub fn is_furniture(c: &str) -> bool {
    let c = canonical(c);
    FURNITURE.contains(&c.as_str())
}

/// Whether `c` names a person.
pub fn is_person(c: &str) -> bool {
    PEOPLE.contains(&canonical(c).as_str())
}

/// Whether `c` names a container.
pub fn is_container_word(c: &str) -> bool {
    CONTAINER_WORDS.contains(&canonical(c).as_str())
}

/// Whether `c` is a drink.
pub fn is_drink(c: &str) -> bool {
    let c = canonical(c);
    DRINKS.contains(&c.as_str())
}

/// Crude singular of an English noun (`boxes` → `box`, `cups` → `cup`).
pub fn singular(w: &str) -> String {
    let w = w.trim();
    for (suffix, repl) in [("ies", "y"), ("ches", "ch"), ("shes", "sh"), ("xes", "x"), ("sses", "ss")] {
        if let Some(stem) = w.strip_suffix(suffix)
            && stem.len() >= 2
        {
            return format!("{stem}{repl}");
        }
    }
    if let Some(stem) = w.strip_suffix('s')
        && stem.len() >= 3
        && !stem.ends_with('s')
        && !stem.ends_with('u')
    {
        return stem.to_owned();
    }
    w.to_owned()
}

/// The category a noun stands for (synonyms folded): `mug` → `cup`,
/// `beverage` → `drink`, `countertop` → `counter`.
pub fn canonical(w: &str) -> String {
    let s = singular(&w.to_lowercase());
    let c = match s.as_str() {
        "mug" | "glass" | "teacup" => "cup",
        "beverage" => "drink",
        "countertop" => "counter",
        "couch" => "sofa",
        "human" | "man" | "woman" | "guest" | "customer" | "user" | "people" => "person",
        "cube" => "block",
        "trash" | "wastebasket" => "bin",
        other => other,
    };
    c.to_owned()
}

/// Classes for sorting by category: a container phrase that names a class
/// takes every member.
pub const CLASSES: &[(&str, &[&str])] = &[
    ("fruit", &["apple", "banana", "orange", "lemon", "pear", "peach", "grape", "strawberry", "lime", "plum"]),
    ("drink", &["bottle", "can", "juice", "soda", "water", "milk", "cola", "coke", "beer"]),
    ("toy", &["block", "ball", "toy", "car", "duck", "doll", "teddy", "dinosaur"]),
    ("stationery", &["pen", "pencil", "marker", "eraser", "stapler", "notebook", "book", "scissors", "ruler"]),
    ("tableware", &["cup", "plate", "bowl", "spoon", "fork", "knife", "dish", "mug"]),
    ("snack", &["cookie", "chip", "cracker", "candy", "biscuit", "chocolate"]),
    ("vegetable", &["carrot", "tomato", "potato", "onion", "pepper", "cucumber", "broccoli"]),
];

/// The class of a category, if any (`apple` → `fruit`).
pub fn class_of(category: &str) -> Option<&'static str> {
    let c = canonical(category);
    CLASSES.iter().find(|(_, members)| members.contains(&c.as_str())).map(|(name, _)| *name)
}

/// Words of colour, size and state the rule planner keeps as attributes.
pub const ATTRIBUTES: &[&str] = &[
    "red", "blue", "green", "yellow", "white", "black", "pink", "purple", "brown", "grey", "gray", "small", "big",
    "large", "little", "tall", "short", "empty", "full", "plastic", "glass", "metal", "wooden", "paper", "left",
    "right",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn singulars_and_synonyms() {
        for (w, s) in
            [("boxes", "box"), ("cups", "cup"), ("bottles", "bottle"), ("glass", "glass"), ("berries", "berry")]
        {
            assert_eq!(singular(w), s, "{w}");
        }
        assert_eq!(canonical("Mugs"), "cup");
        assert_eq!(class_of("apples"), Some("fruit"));
        assert_eq!(normalise_category(" Paper Cup "), "paper_cup");
    }

    #[test]
    fn a_tidy_up_leaves_books_and_fixtures_on_the_desk() {
        let on_desk = |r: &str, category: &str, container: bool| Entity {
            r#ref: r.into(),
            category: category.into(),
            phrases: vec![category.replace('_', " ")],
            support: Some("desk_1".into()),
            container,
            size: None,
        };
        let scene = Scene {
            entities: vec![
                on_desk("cup_1", "cup", false),
                on_desk("book_1", "book", false),
                on_desk("notebook_1", "spiral_notebook", false),
                on_desk("lamp_1", "lamp", false),
                on_desk("pen_1", "pen", false),
                on_desk("tray_1", "tray", true),
            ],
        };
        let refs: Vec<&str> = scene.clutter_on("desk_1").iter().map(|e| e.r#ref.as_str()).collect();
        assert_eq!(refs, ["cup_1", "pen_1"]);
    }

    #[test]
    fn a_summary_with_a_bad_size_names_the_field() {
        let entity = |size: Option<pb::Vec3>| pb::SceneEntity { r#ref: "tray_1".into(), size, ..Default::default() };
        let summary =
            |sizes: Vec<Option<pb::Vec3>>| pb::SceneSummary { entities: sizes.into_iter().map(entity).collect() };
        let v = |x: f64, y: f64, z: f64| Some(pb::Vec3 { x, y, z });
        assert_eq!(validate_summary(&summary(vec![None, v(0.36, 0.26, 0.06), v(0.0, 0.0, 0.0)])), Ok(()));
        for (bad, field) in [
            (v(f64::NAN, 0.2, 0.1), "scene.entities[1].size.x"),
            (v(0.3, -0.01, 0.1), "scene.entities[1].size.y"),
            (v(0.3, 0.2, f64::INFINITY), "scene.entities[1].size.z"),
        ] {
            let err = validate_summary(&summary(vec![None, bad])).err().unwrap_or_default();
            assert!(err.starts_with(field), "{err}");
        }
        let s = Scene::from(&summary(vec![v(0.36, 0.26, 0.06)]));
        assert_eq!(s.entities[0].size, Some([0.36, 0.26, 0.06]));
    }

    #[test]
    fn entities_answer_to_phrases() {
        let e = Entity {
            r#ref: "cup_1".into(),
            category: "cup".into(),
            phrases: vec!["red coffee mug".into()],
            support: Some("desk_1".into()),
            container: false,
            size: None,
        };
        assert!(e.answers_to("mug"));
        assert!(e.answers_to("coffee"));
        assert!(e.answers_to("cups"));
        assert!(!e.answers_to("bottle"));
        assert!(e.has_attribute("red"));
    }
}
