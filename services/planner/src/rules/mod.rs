//! The embedded rule planner (`rules`, the default backend): instruction →
//! intents ([`parse`]) → a task program built from the subtask templates of
//! [`templates`], expanded with the scene summary. Deterministic, no network.
//!
//! An instruction the grammar does not cover is [`RulesError::Unsupported`]
//! (listing what is supported); one it understands but cannot expand with
//! the scene it was given (tidy a desk with nothing known on it, sort with
//! no containers) is [`RulesError::Scene`]. It never guesses a wrong plan.

pub(crate) mod parse;
pub mod replan;
pub mod templates;

use cybo_model::{Plan, RelationKind, Subtask, validate_plan};

use crate::scene::{self, Entity, Scene, is_container_word, is_drink, is_furniture, is_person, usable_ref};
use parse::{Clause, Intent, Np, Prep};
use templates::{Hand, Obj, Place};

/// What the rule planner supports, for error messages and docs.
pub const SUPPORTED: &str = "pick-and-place (\"put the cup in the tray\", \"place the coffee on the table\"), \
fetch (\"fetch the bottle\"), bring (\"bring me a bottle\", \"I'm thirsty\", \"I'm in a bad mood, bring me a drink\"), \
deliver (\"deliver the basket to the table\"), grasp (\"grasp the bottle\"), pick up (\"pick up the cup\"), \
tidy (\"tidy up the desk\", \"clear the table\"), sort (\"sort the objects into the containers by category\", \"sort the table: fruit into the basket, drinks onto the tray\"), \
find (\"find the person\"), go to (\"go to the table\"), and sequences of these joined by \"and then\", \"then\" or commas";

/// Why the rule planner produced no plan.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RulesError {
    /// The instruction is outside the rule planner's grammar.
    #[error(
        "the rule planner cannot compile {instruction:?}: {reason}. It supports: {SUPPORTED}; for anything else configure a VLM backend (planner.backend = \"openai\" or \"ollama\")"
    )]
    Unsupported {
        /// The instruction as given.
        instruction: String,
        /// What did not match.
        reason: String,
    },
    /// Understood, but the scene summary cannot expand it.
    #[error("the rule planner understood {instruction:?} but cannot expand it: {reason}")]
    Scene {
        /// The instruction as given.
        instruction: String,
        /// What the scene lacks.
        reason: String,
    },
    /// The replan request cannot be served.
    #[error("cannot replan: {0}")]
    Replan(String),
    /// The rule planner built a plan that does not validate (a bug).
    #[error("the rule planner built an invalid plan: {0}")]
    Bug(String),
}

/// A deterministic task id: FNV-1a (32 bit) of the instruction, in hex.
pub fn task_id_for(instruction: &str) -> String {
    let mut h: u32 = 0x811c_9dc5;
    for b in instruction.as_bytes() {
        h ^= u32::from(*b);
        h = h.wrapping_mul(0x0100_0193);
    }
    format!("{h:08x}")
}

/// Compiles `instruction` into a validated plan, using `scene` to expand it.
/// `task_id` empty: [`task_id_for`] the instruction.
pub fn compile(instruction: &str, scene: &Scene, task_id: &str) -> Result<Plan, RulesError> {
    let unsupported = |reason: String| RulesError::Unsupported { instruction: instruction.to_owned(), reason };
    let norm = parse::normalise(instruction);
    if norm.is_empty() {
        return Err(unsupported("the instruction is empty".into()));
    }
    let mut intents = Vec::new();
    for c in parse::clauses(&norm) {
        match parse::clause(&c).map_err(|e| unsupported(e.0))? {
            Clause::Intent(i) => intents.push(i),
            Clause::Context => {}
        }
    }
    if intents.is_empty() {
        return Err(unsupported("it states no request".into()));
    }
    let mut b = Builder::new(scene, instruction);
    for intent in &intents {
        b.intent(intent)?;
    }
    let task_id = if task_id.trim().is_empty() { task_id_for(instruction) } else { task_id.trim().to_owned() };
    let plan = Plan { task_id, command: instruction.trim().to_owned(), subtasks: b.subtasks };
    validate_plan(&plan).map_err(|e| RulesError::Bug(e.to_string()))?;
    Ok(plan)
}

/// What the robot holds in a hand.
#[derive(Debug, Clone)]
pub(crate) struct Held {
    pub obj: Obj,
    pub hand: Hand,
}

/// Builds a program subtask by subtask, tracking where the robot stands and
/// what it holds.
#[derive(Debug)]
pub(crate) struct Builder<'a> {
    pub scene: &'a Scene,
    pub instruction: String,
    pub subtasks: Vec<Subtask>,
    pub next_id: u32,
    pub next_obj: u32,
    /// The location key of the current stance.
    pub at: Option<String>,
    /// The object the current stance was chosen for, when it was one: a
    /// stance at a desk for the cup at one end does not reach (or see) the
    /// bottle at the other, so the next pick walks again.
    pub near: Option<String>,
    pub held: Vec<Held>,
    /// The last object mentioned, for "it".
    pub last: Option<Obj>,
    /// Objects this program has put somewhere: ref → (destination, into).
    pub moved: Vec<(String, templates::Place)>,
}

impl<'a> Builder<'a> {
    pub(crate) fn new(scene: &'a Scene, instruction: &str) -> Self {
        Builder {
            scene,
            instruction: instruction.to_owned(),
            subtasks: Vec::new(),
            next_id: 1,
            next_obj: 1,
            at: None,
            near: None,
            held: Vec::new(),
            last: None,
            moved: Vec::new(),
        }
    }

    fn scene_err(&self, reason: String) -> RulesError {
        RulesError::Scene { instruction: self.instruction.clone(), reason }
    }

    fn unsupported(&self, reason: String) -> RulesError {
        RulesError::Unsupported { instruction: self.instruction.clone(), reason }
    }

    pub(crate) fn push(&mut self, mut st: Subtask) {
        st.subtask_id = self.next_id;
        self.next_id += 1;
        self.subtasks.push(st);
    }

    fn fresh_ref(&mut self) -> String {
        let r = format!("obj_{}", self.next_obj);
        self.next_obj += 1;
        r
    }

    fn intent(&mut self, intent: &Intent) -> Result<(), RulesError> {
        match intent {
            Intent::Fetch(np) | Intent::Pick(np) => {
                let obj = self.object(np)?;
                self.pick(&obj, false)
            }
            Intent::Grasp(np) => {
                let obj = self.object(np)?;
                self.pick(&obj, true)
            }
            Intent::Bring(np) => {
                let person = self.person();
                if !self.subtasks.iter().any(|s| s.target.r#ref.as_deref() == Some(person.r#ref.as_str())) {
                    self.push(templates::find(&person.as_obj()));
                }
                let obj = self.object(np)?;
                if !self.holds(&obj) {
                    self.pick(&obj, false)?;
                }
                self.hand_over(&obj, &person)
            }
            Intent::Place { object, prep, dest, deliver: _ } => {
                let obj = self.object(object)?;
                if dest.speaker {
                    let person = self.person();
                    if !self.holds(&obj) {
                        self.pick(&obj, false)?;
                    }
                    return self.hand_over(&obj, &person);
                }
                let place = self.place_of(dest, *prep)?;
                if !self.holds(&obj) {
                    self.pick(&obj, false)?;
                }
                self.place(&obj, &place)
            }
            Intent::Tidy { support, container } => self.tidy(support, container.as_ref()),
            Intent::Sort { on, rules } => self.sort(on.as_ref(), rules),
            Intent::Find(np) => {
                if np.speaker || is_person(&np.head) {
                    let p = self.person();
                    self.push(templates::find(&p.as_obj()));
                    return Ok(());
                }
                let obj = self.object(np)?;
                if obj.known {
                    self.push(templates::find(&obj));
                }
                Ok(())
            }
            Intent::GoTo(np) => {
                if np.speaker || is_person(&np.head) {
                    let p = self.person();
                    return self.approach_person(&p);
                }
                if is_furniture(&np.head) || is_container_word(&np.head) {
                    let place = self.place_of(np, Prep::To)?;
                    return self.approach_place(&place);
                }
                let obj = self.object(np)?;
                self.approach_obj(&obj)
            }
        }
    }

    fn holds(&self, obj: &Obj) -> bool {
        self.held.iter().any(|h| h.obj.r#ref == obj.r#ref)
    }

    fn free_hand(&self) -> Result<Hand, RulesError> {
        for hand in [Hand::Right, Hand::Left] {
            if !self.held.iter().any(|h| h.hand == hand) {
                return Ok(hand);
            }
        }
        Err(self.scene_err("both hands are already holding an object".into()))
    }

    /// The person to serve: the scene's first person, else `person_1`.
    pub(crate) fn person(&self) -> Place {
        match self.scene.person() {
            Some(p) if usable_ref(&p.r#ref) => Place {
                r#ref: p.r#ref.clone(),
                phrase: "person".into(),
                category: "person".into(),
                container: false,
                support: None,
            },
            _ => Place {
                r#ref: "person_1".into(),
                phrase: "person".into(),
                category: "person".into(),
                container: false,
                support: None,
            },
        }
    }

    /// Resolves an object phrase against the scene.
    fn object(&mut self, np: &Np) -> Result<Obj, RulesError> {
        if np.pronoun {
            return self
                .last
                .clone()
                .ok_or_else(|| self.unsupported("\"it\" refers to no object mentioned before".into()));
        }
        if np.speaker || is_person(&np.head) {
            return Err(self.unsupported("people cannot be picked up".into()));
        }
        if np.head.is_empty() {
            return Err(self.unsupported("an object is missing".into()));
        }
        if is_furniture(&np.head) {
            return Err(self.unsupported(format!("a {} is furniture and cannot be picked up", np.head)));
        }
        // A held object mentioned again.
        if let Some(h) = self.held.iter().find(|h| h.obj.category.as_deref() == Some(np.head.as_str())) {
            let o = h.obj.clone();
            self.last = Some(o.clone());
            return Ok(o);
        }
        let support = match &np.on {
            Some(s) => Some(self.place_of(s, Prep::Onto)?),
            None => None,
        };
        let mut matches: Vec<&Entity> = if np.head == "drink" {
            // Any drink: the most preferred drink category present.
            let drinks: Vec<&Entity> = self
                .scene
                .entities
                .iter()
                .filter(|e| e.is_movable() && !e.container && is_drink(&e.category))
                .collect();
            let best = scene::DRINKS.iter().find(|d| drinks.iter().any(|e| scene::canonical(&e.category) == **d));
            match best {
                Some(d) => drinks.into_iter().filter(|e| scene::canonical(&e.category) == *d).collect(),
                None => drinks,
            }
        } else {
            self.scene.find(&np.head, &np.attributes).into_iter().filter(|e| e.is_movable()).collect()
        };
        if let Some(s) = &support {
            let on: Vec<&Entity> =
                matches.iter().copied().filter(|e| e.support.as_deref() == Some(s.r#ref.as_str())).collect();
            if !on.is_empty() {
                matches = on;
            }
        }
        let obj = match matches.as_slice() {
            [one] if usable_ref(&one.r#ref) => {
                let mut o = Obj::known(one, self.scene);
                // Where this program put it last.
                if let Some((_, place)) = self.moved.iter().rev().find(|(r, _)| *r == o.r#ref) {
                    let kind = if place.container { RelationKind::In } else { RelationKind::On };
                    o.relations = vec![templates::relation(kind, place)];
                    o.support = Some(place.r#ref.clone());
                    o.stance = Some(place.location());
                }
                o
            }
            [] => {
                let r = self.fresh_ref();
                let category = if np.head == "drink" { None } else { Some(np.head.clone()) };
                let mut o = Obj::unknown(r, np.text.clone(), category, np.attributes.clone());
                if let Some(s) = &support {
                    o.relations.push(templates::relation(RelationKind::On, s));
                    o.support = Some(s.r#ref.clone());
                }
                o
            }
            many => {
                let r = self.fresh_ref();
                let category = scene::canonical(&many[0].category);
                let phrase = if np.head == "drink" { many[0].phrase() } else { np.text.clone() };
                let mut o = Obj::unknown(r, phrase, Some(category), np.attributes.clone());
                o.known = true;
                let first_support = many[0].support.clone();
                if let Some(s) = &support {
                    o.relations.push(templates::relation(RelationKind::On, s));
                    o.support = Some(s.r#ref.clone());
                } else if let Some(fs) = first_support
                    && many.iter().all(|e| e.support.as_deref() == Some(fs.as_str()))
                    && usable_ref(&fs)
                {
                    let s = self.place_entity(&fs);
                    o.relations.push(templates::relation(RelationKind::On, &s));
                    o.support = Some(fs);
                }
                o.relations.push(cybo_model::Relation {
                    relation: RelationKind::ClosestToRobot,
                    r#ref: None,
                    phrase: None,
                });
                o
            }
        };
        if !obj.known {
            self.push(templates::find(&obj));
        }
        self.last = Some(obj.clone());
        Ok(obj)
    }

    /// A place for an entity ref of the scene.
    fn place_entity(&self, r: &str) -> Place {
        match self.scene.get(r) {
            Some(e) => Place::known(e),
            None => Place {
                r#ref: r.to_owned(),
                phrase: cybo_model::validate::groundable_category(r).unwrap_or(r).replace('_', " "),
                category: cybo_model::validate::groundable_category(r).unwrap_or(r).to_owned(),
                container: false,
                support: None,
            },
        }
    }

    /// Resolves a destination phrase: a scene entity, else a groundable
    /// name `<category>_1`.
    fn place_of(&self, np: &Np, prep: Prep) -> Result<Place, RulesError> {
        if np.head.is_empty() || np.pronoun {
            return Err(self.unsupported("the destination is missing".into()));
        }
        let found: Vec<&Entity> = self.scene.find(&np.head, &np.attributes);
        let found: Vec<&Entity> =
            found.into_iter().filter(|e| usable_ref(&e.r#ref) && !is_person(&e.category)).collect();
        // "the other table": not the one the object rests on, nor the one
        // the robot stands at
        let found: Vec<&Entity> = if np.other {
            let here = [self.last.as_ref().and_then(|o| o.support.as_deref()), self.at.as_deref()];
            let others: Vec<&Entity> =
                found.iter().copied().filter(|e| !here.contains(&Some(e.r#ref.as_str()))).collect();
            if others.is_empty() && !found.is_empty() {
                return Err(self.scene_err(format!("there is no other {} than the one here", np.head)));
            }
            others
        } else {
            found
        };
        if let Some(e) = found.first() {
            return Ok(Place::known(e));
        }
        let category = scene::normalise_category(&np.head);
        if category.is_empty() || !usable_ref(&format!("{category}_1")) {
            return Err(self.unsupported(format!("\"{}\" is not a destination the rule planner can name", np.text)));
        }
        let container = match prep {
            Prep::Into => true,
            Prep::Onto => false,
            Prep::To => is_container_word(&category),
        };
        Ok(Place { r#ref: format!("{category}_1"), phrase: np.text.clone(), category, container, support: None })
    }

    /// Walks to `loc` unless already there.
    fn approach_obj(&mut self, obj: &Obj) -> Result<(), RulesError> {
        let loc = obj.location();
        if self.at.as_deref() != Some(loc.as_str()) || self.near.as_deref() != Some(obj.r#ref.as_str()) {
            let carrying = self.held.first().map(|h| (h.obj.clone(), h.hand));
            self.push(templates::approach_object(obj, carrying.as_ref()));
            self.at = Some(loc);
            self.near = Some(obj.r#ref.clone());
        }
        Ok(())
    }

    fn approach_place(&mut self, place: &Place) -> Result<(), RulesError> {
        let loc = place.location();
        if self.at.as_deref() != Some(loc.as_str()) {
            let carrying = self.held.first().map(|h| (h.obj.clone(), h.hand));
            self.push(templates::approach_place(place, carrying.as_ref()));
            self.at = Some(loc);
        }
        // (the place's own approach moves the stance to the destination)
        self.near = None;
        Ok(())
    }

    fn approach_person(&mut self, person: &Place) -> Result<(), RulesError> {
        if self.at.as_deref() != Some(person.r#ref.as_str()) {
            let carrying = self.held.first().map(|h| (h.obj.clone(), h.hand));
            self.push(templates::approach_person(person, carrying.as_ref()));
            self.at = Some(person.r#ref.clone());
            self.near = None;
        }
        Ok(())
    }

    fn pick(&mut self, obj: &Obj, grasp_only: bool) -> Result<(), RulesError> {
        if self.holds(obj) {
            return Ok(());
        }
        let hand = self.free_hand()?;
        self.approach_obj(obj)?;
        self.push(templates::pick(obj, hand, grasp_only));
        self.held.push(Held { obj: obj.clone(), hand });
        Ok(())
    }

    fn release(&mut self, obj: &Obj) -> Hand {
        let pos = self.held.iter().position(|h| h.obj.r#ref == obj.r#ref);
        match pos {
            Some(i) => self.held.remove(i).hand,
            None => Hand::Right,
        }
    }

    fn place(&mut self, obj: &Obj, place: &Place) -> Result<(), RulesError> {
        self.approach_place(place)?;
        let hand = self.held.iter().find(|h| h.obj.r#ref == obj.r#ref).map_or(Hand::Right, |h| h.hand);
        self.push(templates::place(obj, place, hand));
        self.release(obj);
        self.moved.push((obj.r#ref.clone(), place.clone()));
        Ok(())
    }

    fn hand_over(&mut self, obj: &Obj, person: &Place) -> Result<(), RulesError> {
        self.approach_person(person)?;
        let hand = self.held.iter().find(|h| h.obj.r#ref == obj.r#ref).map_or(Hand::Right, |h| h.hand);
        self.push(templates::hand_over(obj, person, hand));
        self.release(obj);
        Ok(())
    }

    fn tidy(&mut self, support: &Np, container: Option<&Np>) -> Result<(), RulesError> {
        let candidates: Vec<&Entity> =
            self.scene.find(&support.head, &support.attributes).into_iter().filter(|e| usable_ref(&e.r#ref)).collect();
        let Some(s) = candidates.first().copied() else {
            return Err(self.scene_err(format!(
                "no {} is known in the scene summary, so the objects to tidy are unknown",
                support.text
            )));
        };
        let support_place = Place::known(s);
        let clutter: Vec<Entity> = self.scene.clutter_on(&s.r#ref).into_iter().cloned().collect();
        if clutter.is_empty() {
            return Err(self.scene_err(format!("no loose objects are known on {}", s.r#ref)));
        }
        let container = match container {
            Some(c) => self.place_of(c, Prep::Into)?,
            None => {
                // the roomiest container on the same support (three things
                // in a 26 × 22 cm basket left the last one no room clear of
                // the others, when a 36 × 26 cm tray stood beside it), else
                // any
                let all = self.scene.containers();
                let on_same: Vec<&Entity> = all
                    .iter()
                    .copied()
                    .filter(|c| c.support.as_deref() == Some(s.r#ref.as_str()) && usable_ref(&c.r#ref))
                    .collect();
                let any = all.iter().copied().find(|c| usable_ref(&c.r#ref));
                match roomiest(&on_same).or(any) {
                    Some(c) => Place::known(c),
                    None => {
                        return Err(self.scene_err(format!(
                            "no container is known to tidy {} into; name one (\"tidy up the desk into the basket\")",
                            s.r#ref
                        )));
                    }
                }
            }
        };
        let mut categories: Vec<String> = Vec::new();
        for e in &clutter {
            let obj = if usable_ref(&e.r#ref) {
                Obj::known(e, self.scene)
            } else {
                let r = self.fresh_ref();
                let mut o = Obj::unknown(r, e.phrase(), Some(e.category.clone()), vec![]);
                o.known = true;
                o.relations.push(templates::relation(RelationKind::On, &support_place));
                o.support = Some(s.r#ref.clone());
                o
            };
            if !categories.contains(&e.category) {
                categories.push(e.category.clone());
            }
            self.pick(&obj, false)?;
            self.place(&obj, &container)?;
            self.last = Some(obj);
        }
        categories.sort();
        self.push(templates::check_cleared(&support_place, &categories));
        Ok(())
    }

    fn sort(&mut self, on: Option<&Np>, rules: &[(Np, Np)]) -> Result<(), RulesError> {
        let containers: Vec<&Entity> = self.scene.containers().into_iter().filter(|c| usable_ref(&c.r#ref)).collect();
        if containers.is_empty() {
            return Err(self.scene_err("no containers are known in the scene summary".into()));
        }
        // every entity that answers to the support's phrase: a survey may
        // have named one table twice (`table_1`, `coffee_table_1`)
        let support: Option<Vec<String>> = match on {
            Some(np) => {
                let found = self.scene.find(&np.head, &np.attributes);
                if found.is_empty() {
                    return Err(self.scene_err(format!("no {} is known in the scene summary", np.text)));
                }
                Some(found.iter().map(|e| e.r#ref.clone()).collect())
            }
            None => None,
        };
        let container_refs: Vec<&str> = containers.iter().map(|c| c.r#ref.as_str()).collect();
        let objects: Vec<Entity> = self
            .scene
            .entities
            .iter()
            .filter(|e| e.is_movable() && !e.container && !e.held())
            .filter(|e| !e.support.as_deref().is_some_and(|s| container_refs.contains(&s)))
            .filter(|e| support.as_ref().is_none_or(|s| e.support.as_ref().is_some_and(|x| s.contains(x))))
            .cloned()
            .collect();
        if objects.is_empty() {
            return Err(self.scene_err("no loose objects are known to sort".into()));
        }
        // the instruction's own rules ("drinks onto the tray") first
        let mut ruled: Vec<(&Np, &Entity)> = Vec::new();
        for (what, dest) in rules {
            let found = self.scene.find(&dest.head, &dest.attributes);
            let Some(c) = found.into_iter().find(|e| container_refs.contains(&e.r#ref.as_str())) else {
                return Err(self.scene_err(format!("no container {} is known in the scene summary", dest.text)));
            };
            ruled.push((what, c));
        }
        let mut assignments = Vec::new();
        for o in &objects {
            let by_rule = ruled.iter().find(|(what, _)| {
                let kind = scene::singular(&what.head);
                scene::canonical(&o.category) == scene::canonical(&kind)
                    || scene::class_of(&o.category) == Some(kind.as_str())
                    || o.answers_to(&what.head)
            });
            if let Some((_, c)) = by_rule {
                assignments.push((o.clone(), Place::known(c)));
                continue;
            }
            if !rules.is_empty() {
                // sorted by the rules only: what no rule names stays
                continue;
            }
            let c = choose_container(o, &containers).ok_or_else(|| {
                let names: Vec<String> = containers.iter().map(|c| format!("{} ({})", c.r#ref, c.phrase())).collect();
                self.scene_err(format!(
                    "no container is labelled for {} ({}); containers: {}",
                    o.r#ref,
                    o.category,
                    names.join(", ")
                ))
            })?;
            assignments.push((o.clone(), Place::known(c)));
        }
        if assignments.is_empty() {
            return Err(self.scene_err("no loose object is of a kind the sort's rules name".into()));
        }
        for (e, place) in assignments {
            if !usable_ref(&e.r#ref) {
                return Err(self.scene_err(format!("object ref {:?} is not a groundable name", e.r#ref)));
            }
            let obj = Obj::known(&e, self.scene);
            self.pick(&obj, false)?;
            self.place(&obj, &place)?;
        }
        Ok(())
    }
}

/// The container of `cs` with the largest floor (its size's x · y), the
/// first of equals; the first when no size is known.
fn roomiest<'e>(cs: &[&'e Entity]) -> Option<&'e Entity> {
    let floor = |e: &Entity| e.size.map_or(0.0, |v| v[0] * v[1]);
    cs.iter().copied().fold(None, |best, c| match best {
        Some(b) if floor(b) >= floor(c) => Some(b),
        _ => Some(c),
    })
}

/// The container whose category or phrases name the object's category (best)
/// or its class (`fruit basket` for an apple).
fn choose_container<'e>(o: &Entity, containers: &[&'e Entity]) -> Option<&'e Entity> {
    let cat = scene::canonical(&o.category);
    let by_category = containers.iter().find(|c| {
        c.phrases.iter().any(|p| p.split(' ').any(|w| scene::canonical(w) == cat))
            || c.category.split('_').any(|w| w != c.category && scene::canonical(w) == cat)
    });
    if let Some(c) = by_category {
        return Some(c);
    }
    let class = scene::class_of(&cat)?;
    containers
        .iter()
        .find(|c| {
            c.phrases.iter().any(|p| p.split(' ').any(|w| scene::singular(w) == class))
                || c.category.split('_').any(|w| w == class)
        })
        .copied()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_ids_are_stable() {
        assert_eq!(task_id_for("Help me tidy up the desk."), task_id_for("Help me tidy up the desk."));
        assert_eq!(task_id_for("a").len(), 8);
    }

    #[test]
    fn a_tidy_up_uses_the_roomiest_container_on_the_desk() {
        let e = |r: &str, category: &str, support: Option<&str>, container: bool, size: Option<[f64; 3]>| Entity {
            r#ref: r.into(),
            category: category.into(),
            phrases: vec![category.into()],
            support: support.map(str::to_owned),
            container,
            size,
        };
        let scene = |basket: Option<[f64; 3]>, tray: Option<[f64; 3]>| Scene {
            entities: vec![
                e("desk_1", "desk", None, false, Some([0.6, 1.4, 0.75])),
                e("basket_1", "basket", Some("desk_1"), true, basket),
                e("cup_1", "cup", Some("desk_1"), false, Some([0.08, 0.08, 0.1])),
                e("can_1", "can", Some("desk_1"), false, None),
                e("tray_1", "tray", Some("desk_1"), true, tray),
                // roomier, but on the floor
                e("bin_1", "bin", Some("floor"), true, Some([0.5, 0.5, 0.4])),
            ],
        };
        let places = |s: &Scene| -> Vec<String> {
            let plan = compile("Help me tidy up the desk", s, "").map_err(|e| e.to_string());
            let plan = plan.unwrap_or_else(|e| panic!("{e}"));
            plan.subtasks.iter().filter_map(|t| t.destination.as_ref()?.r#ref.clone()).collect()
        };
        let (basket, tray) = (Some([0.26, 0.22, 0.12]), Some([0.36, 0.26, 0.06]));
        assert_eq!(places(&scene(basket, tray)), ["tray_1", "tray_1"]);
        assert_eq!(places(&scene(tray, basket)), ["basket_1", "basket_1"], "the basket is the roomier here");
        // unknown sizes, or equal ones: the first in the summary
        assert_eq!(places(&scene(None, None)), ["basket_1", "basket_1"]);
        assert_eq!(places(&scene(tray, tray)), ["basket_1", "basket_1"]);
        assert_eq!(places(&scene(None, tray)), ["tray_1", "tray_1"]);
    }

    #[test]
    fn unsupported_lists_what_is_supported() {
        let err = compile("dance the tango", &Scene::default(), "").err().map(|e| e.to_string()).unwrap_or_default();
        assert!(err.contains("cannot compile"), "{err}");
        assert!(err.contains("tidy"), "{err}");
    }
}
