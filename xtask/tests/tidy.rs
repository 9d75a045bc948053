//! The workspace's structural invariants (`docs/ARCHITECTURE.md`), checked on every `cargo test`:
//!
//! - each crate uses only the spacer crates its row of ARCHITECTURE's table allows;
//! - the operator's binary and the model crate link neither the synthetic-data generator, the
//!   training crate nor a progress-bar library;
//! - no module of a crate imports from a module that imports from it;
//! - no non-test function is longer than [`MAX_FN_LINES`] lines;
//! - no tracked file carries development-history labels (work-period ordinals, helper tags,
//!   issue numbers, clock times).
//!
//! Each check is a function of plain inputs, so that the tests at the bottom can show it failing
//! on a made-up workspace that breaks it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The longest a non-test function may be, counted from its `fn` line to its closing brace.
const MAX_FN_LINES: usize = 120;

/// Crates whose normal-dependency closure must not contain [`TRAINING_ONLY`].
const OPERATOR_CRATES: [&str; 2] = ["spacer-cli", "spacer-model"];

/// Packages only training and data generation may link.
const TRAINING_ONLY: [&str; 3] = ["spacer-synth", "spacer-train", "indicatif"];

fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

// ---------------------------------------------------------------------------------------------
// Crate graph.

/// One package of `cargo metadata`: its name and its dependencies' names with their kinds
/// (`None` for normal, `Some("dev")`, `Some("build")`).
#[derive(Debug, Clone, Default)]
struct Package {
    deps: Vec<(String, Option<String>)>,
}

/// The resolved dependency graph of the workspace, by package name.
fn metadata() -> BTreeMap<String, Package> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--locked"])
        .current_dir(workspace_root())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("metadata is JSON");
    let names: BTreeMap<&str, &str> = doc["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            (
                p["id"].as_str().expect("package id"),
                p["name"].as_str().expect("package name"),
            )
        })
        .collect();
    let mut graph = BTreeMap::new();
    for node in doc["resolve"]["nodes"].as_array().expect("resolve nodes") {
        let name = names[node["id"].as_str().expect("node id")].to_string();
        let mut pkg = Package::default();
        for dep in node["deps"].as_array().expect("node deps") {
            let dep_name = names[dep["pkg"].as_str().expect("dep pkg")].to_string();
            for kind in dep["dep_kinds"].as_array().expect("dep kinds") {
                let kind = kind["kind"].as_str().map(str::to_string);
                pkg.deps.push((dep_name.clone(), kind));
            }
        }
        graph.insert(name, pkg);
    }
    graph
}

/// The table "| crate | uses |" of ARCHITECTURE.md: crate -> the spacer crates it may use
/// (`None` for "every crate").
fn allowed_uses(architecture: &str) -> BTreeMap<String, Option<BTreeSet<String>>> {
    let mut table = BTreeMap::new();
    for line in architecture.lines() {
        let cells: Vec<&str> = line
            .trim()
            .trim_matches('|')
            .split('|')
            .map(str::trim)
            .collect();
        let [krate, uses] = cells.as_slice() else {
            continue;
        };
        if !(krate.starts_with("spacer-") || *krate == "xtask") {
            continue;
        }
        let allowed = match *uses {
            "every crate" => None,
            "(none)" => Some(BTreeSet::new()),
            list => Some(list.split(',').map(|s| s.trim().to_string()).collect()),
        };
        table.insert(krate.to_string(), allowed);
    }
    table
}

/// Every normal dependency on a spacer crate that the table does not allow, and every spacer
/// crate the table does not list.
fn forbidden_uses(
    graph: &BTreeMap<String, Package>,
    table: &BTreeMap<String, Option<BTreeSet<String>>>,
) -> Vec<String> {
    let mut found = Vec::new();
    for (name, pkg) in graph {
        if !(name.starts_with("spacer-") || name == "xtask") {
            continue;
        }
        let Some(allowed) = table.get(name) else {
            found.push(format!(
                "{name} has no row in ARCHITECTURE.md's crate table"
            ));
            continue;
        };
        let Some(allowed) = allowed else { continue };
        for (dep, kind) in &pkg.deps {
            if kind.is_none() && dep.starts_with("spacer-") && !allowed.contains(dep) {
                found.push(format!("{name} uses {dep}, which its row does not allow"));
            }
        }
    }
    found
}

/// The packages reachable from `root` through normal dependencies.
fn normal_closure(graph: &BTreeMap<String, Package>, root: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut stack = vec![root.to_string()];
    while let Some(name) = stack.pop() {
        if !seen.insert(name.clone()) {
            continue;
        }
        if let Some(pkg) = graph.get(&name) {
            for (dep, kind) in &pkg.deps {
                if kind.is_none() {
                    stack.push(dep.clone());
                }
            }
        }
    }
    seen.remove(root);
    seen
}

/// Every [`TRAINING_ONLY`] package an operator crate links.
fn operator_links_training(graph: &BTreeMap<String, Package>) -> Vec<String> {
    let mut found = Vec::new();
    for root in OPERATOR_CRATES {
        let closure = normal_closure(graph, root);
        for bad in TRAINING_ONLY {
            if closure.contains(bad) {
                found.push(format!("{root} links {bad}"));
            }
        }
    }
    found
}

// ---------------------------------------------------------------------------------------------
// Sources.

/// The Rust sources of a crate's `src/` folder, with their contents.
fn crate_sources(src: &Path) -> Vec<(PathBuf, String)> {
    let mut out = Vec::new();
    let mut dirs = vec![src.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        let mut entries: Vec<_> = std::fs::read_dir(&dir)
            .expect("source folder")
            .map(|e| e.expect("entry").path())
            .collect();
        entries.sort();
        for path in entries {
            if path.is_dir() {
                dirs.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let text = std::fs::read_to_string(&path).expect("source reads");
                out.push((path, text));
            }
        }
    }
    out
}

/// The text of a source file before its `#[cfg(test)]` module (tests may import anything).
fn non_test_part(text: &str) -> &str {
    text.find("#[cfg(test)]").map_or(text, |i| &text[..i])
}

/// The top-level module a file of `src` belongs to (`src/anchor/net.rs` -> `anchor`), or
/// `None` for the crate root.
fn top_module(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).ok()?;
    let first = rel
        .components()
        .next()?
        .as_os_str()
        .to_string_lossy()
        .into_owned();
    let name = first.trim_end_matches(".rs").to_string();
    (!matches!(name.as_str(), "lib" | "main")).then_some(name)
}

/// The identifiers following `crate::` in `text`.
fn crate_paths(text: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = text;
    while let Some(i) = rest.find("crate::") {
        let before = rest[..i].chars().last();
        rest = &rest[i + "crate::".len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$') {
            continue;
        }
        let mut push = |ident: &str| {
            if !ident.is_empty() {
                out.insert(ident.to_string());
            }
        };
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            for part in group[..end].split(',') {
                let ident: String = part
                    .trim()
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                push(&ident);
            }
        } else {
            let ident: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            push(&ident);
        }
    }
    out
}

/// Item -> defining module, from the crate root's `pub use module::{...}` lines.
fn reexports(root: &str) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    let flat = root.replace('\n', " ");
    for stmt in flat.split(';') {
        let stmt = stmt.trim();
        let Some(path) = stmt
            .strip_prefix("pub use ")
            .or_else(|| stmt.strip_prefix("pub(crate) use "))
        else {
            continue;
        };
        let Some((module, items)) = path.split_once("::") else {
            continue;
        };
        let items = items.trim().trim_start_matches('{').trim_end_matches('}');
        for item in items.split(',') {
            let item = item.trim();
            let name = item.rsplit(" as ").next().unwrap_or(item).trim();
            let name = name.rsplit("::").next().unwrap_or(name);
            if !name.is_empty() {
                out.insert(name.to_string(), module.trim().to_string());
            }
        }
    }
    out
}

/// The import graph between a crate's top-level modules: module -> modules it names in a
/// `crate::module` path, and with `follow_reexports` also the modules defining the items it
/// names through the crate root (`crate::Error`).
fn module_graph(
    files: &[(String, Option<String>, String)],
    follow_reexports: bool,
) -> BTreeMap<String, BTreeSet<String>> {
    let modules: BTreeSet<String> = files.iter().filter_map(|f| f.1.clone()).collect();
    let root = files
        .iter()
        .find(|f| f.1.is_none())
        .map_or("", |f| f.2.as_str());
    let items = reexports(root);
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (_, module, text) in files {
        let Some(module) = module else { continue };
        for ident in crate_paths(non_test_part(text)) {
            let target = if modules.contains(&ident) {
                Some(ident)
            } else if follow_reexports {
                items.get(&ident).cloned()
            } else {
                None
            };
            if let Some(target) = target.filter(|t| t != module) {
                graph.entry(module.clone()).or_default().insert(target);
            }
        }
    }
    graph
}

/// Every cycle of a module graph, each as the modules along it (`a -> b -> a`).
fn cycles(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<String> {
    let mut found = BTreeSet::new();
    for start in graph.keys() {
        // Depth-first from `start`, reporting paths that come back to it through modules that
        // sort after it (so each cycle is reported once, from its smallest module).
        let mut stack = vec![(start.clone(), vec![start.clone()])];
        while let Some((at, path)) = stack.pop() {
            for next in graph.get(&at).into_iter().flatten() {
                if next == start {
                    found.insert(format!("{} -> {start}", path.join(" -> ")));
                } else if next > start && !path.contains(next) {
                    let mut longer = path.clone();
                    longer.push(next.clone());
                    stack.push((next.clone(), longer));
                }
            }
        }
    }
    found.into_iter().collect()
}

/// Functions longer than `max` lines outside test modules: `(name, lines)`.
fn long_functions(text: &str, max: usize) -> Vec<(String, usize)> {
    let lines: Vec<&str> = non_test_part(text).lines().collect();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let trimmed = line.trim_start();
        let indent = &line[..line.len() - trimmed.len()];
        let mut rest = trimmed;
        for prefix in [
            "pub(crate) ",
            "pub(super) ",
            "pub ",
            "const ",
            "async ",
            "unsafe ",
        ] {
            rest = rest.strip_prefix(prefix).unwrap_or(rest);
        }
        let Some(sig) = rest.strip_prefix("fn ") else {
            continue;
        };
        let name: String = sig
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        let closing = format!("{indent}}}");
        if let Some(end) = lines[i + 1..].iter().position(|l| *l == closing) {
            let n = end + 2;
            if n > max {
                out.push((name, n));
            }
        }
    }
    out
}

/// The development-history labels in `text`: a work-period ordinal before the word for a work
/// period, a parenthesised tag ending in the word for an assistant, an issue number in
/// parentheses, and a clock time in UTC (the test below spells each one out).
fn history_labels(text: &str) -> Vec<String> {
    const ORDINALS: [&str; 12] = [
        "first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth",
        "tenth", "eleventh", "twelfth",
    ];
    let lower = text.to_lowercase();
    let mut found = Vec::new();
    let session = ["ses", "sion"].concat();
    for ordinal in ORDINALS {
        let label = format!("{ordinal} {session}");
        if lower.contains(&label) {
            found.push(label);
        }
    }
    let helper_tag = ["help", "er)"].concat();
    if lower.contains(&helper_tag) {
        found.push(helper_tag);
    }
    let issue_tag = ["(is", "sue "].concat();
    for (i, _) in lower.match_indices(&issue_tag) {
        if lower[i + issue_tag.len()..]
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_digit())
        {
            found.push(lower[i..(i + issue_tag.len() + 2).min(lower.len())].to_string());
        }
    }
    let utc = [" ut", "c"].concat();
    for (i, _) in lower.match_indices(&utc) {
        let before: Vec<char> = lower[..i].chars().rev().take(5).collect();
        // "hh:mm utc", read backwards: m m : h h
        let clock = before.len() == 5
            && before[0].is_ascii_digit()
            && before[1].is_ascii_digit()
            && before[2] == ':'
            && before[3].is_ascii_digit()
            && before[4].is_ascii_digit();
        if clock {
            found.push(lower[i - 5..i + utc.len()].to_string());
        }
    }
    found
}

/// The tracked files of the repository.
fn tracked_files() -> Vec<PathBuf> {
    let out = Command::new("git")
        .args(["ls-files", "-z"])
        .current_dir(workspace_root())
        .output()
        .expect("git ls-files runs");
    assert!(out.status.success(), "git ls-files failed");
    out.stdout
        .split(|&b| b == 0)
        .filter(|p| !p.is_empty())
        .map(|p| workspace_root().join(String::from_utf8_lossy(p).as_ref()))
        .collect()
}

/// The crates' and xtask's `src/` folders.
fn source_folders() -> Vec<PathBuf> {
    let root = workspace_root();
    let mut out: Vec<PathBuf> = std::fs::read_dir(root.join("crates"))
        .expect("crates folder")
        .map(|e| e.expect("entry").path().join("src"))
        .filter(|p| p.is_dir())
        .collect();
    out.push(root.join("xtask/src"));
    out.sort();
    out
}

// ---------------------------------------------------------------------------------------------
// The checks on this workspace.

#[test]
fn every_crate_uses_only_the_crates_its_architecture_row_allows() {
    let architecture = std::fs::read_to_string(workspace_root().join("docs/ARCHITECTURE.md"))
        .expect("ARCHITECTURE.md reads");
    let table = allowed_uses(&architecture);
    assert!(
        table.len() >= 10,
        "the crate table has {} rows",
        table.len()
    );
    let found = forbidden_uses(&metadata(), &table);
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn the_operator_binary_links_no_training_code() {
    let found = operator_links_training(&metadata());
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn no_crate_has_an_import_cycle_between_its_modules() {
    let mut found = Vec::new();
    for src in source_folders() {
        let files: Vec<(String, Option<String>, String)> = crate_sources(&src)
            .into_iter()
            .map(|(path, text)| (path.display().to_string(), top_module(&src, &path), text))
            .collect();
        for cycle in cycles(&module_graph(&files, false)) {
            found.push(format!("{}: {cycle}", src.display()));
        }
    }
    assert!(found.is_empty(), "{}", found.join("\n"));
}

#[test]
fn no_function_outside_tests_is_longer_than_the_limit() {
    let mut found = Vec::new();
    for src in source_folders() {
        for (path, text) in crate_sources(&src) {
            for (name, n) in long_functions(&text, MAX_FN_LINES) {
                found.push(format!("{}: fn {name} has {n} lines", path.display()));
            }
        }
    }
    assert!(
        found.is_empty(),
        "split these at their seams (at most {MAX_FN_LINES} lines):\n{}",
        found.join("\n")
    );
}

#[test]
fn no_tracked_file_carries_development_history_labels() {
    let mut found = Vec::new();
    for path in tracked_files() {
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue; // binary files
        };
        for label in history_labels(&text) {
            found.push(format!("{}: {label:?}", path.display()));
        }
    }
    assert!(found.is_empty(), "{}", found.join("\n"));
}

// ---------------------------------------------------------------------------------------------
// Each check fails on a workspace that breaks its invariant.

fn package(deps: &[(&str, Option<&str>)]) -> Package {
    Package {
        deps: deps
            .iter()
            .map(|(d, k)| (d.to_string(), k.map(str::to_string)))
            .collect(),
    }
}

#[test]
fn a_dependency_outside_the_table_is_reported_and_a_dev_dependency_is_not() {
    let table = allowed_uses(
        "| crate | uses |\n|---|---|\n| spacer-model | spacer-prefs |\n| spacer-prefs | (none) |",
    );
    let mut graph = BTreeMap::new();
    graph.insert("spacer-prefs".to_string(), package(&[]));
    graph.insert(
        "spacer-model".to_string(),
        package(&[("spacer-prefs", None), ("spacer-synth", Some("dev"))]),
    );
    assert!(forbidden_uses(&graph, &table).is_empty());
    graph.insert(
        "spacer-model".to_string(),
        package(&[("spacer-prefs", None), ("spacer-synth", None)]),
    );
    assert_eq!(
        forbidden_uses(&graph, &table),
        vec!["spacer-model uses spacer-synth, which its row does not allow".to_string()]
    );
}

#[test]
fn a_training_crate_reached_through_a_dependency_is_reported() {
    let mut graph = BTreeMap::new();
    graph.insert("spacer-cli".to_string(), package(&[("spacer-model", None)]));
    graph.insert("spacer-model".to_string(), package(&[("spacer-nn", None)]));
    graph.insert("spacer-nn".to_string(), package(&[("indicatif", None)]));
    assert_eq!(
        operator_links_training(&graph),
        vec![
            "spacer-cli links indicatif".to_string(),
            "spacer-model links indicatif".to_string()
        ]
    );
}

#[test]
fn a_cycle_through_a_reexported_item_is_found() {
    let file = |name: &str, module: Option<&str>, text: &str| {
        (
            name.to_string(),
            module.map(str::to_string),
            text.to_string(),
        )
    };
    let files = vec![
        file(
            "lib.rs",
            None,
            "mod a;\nmod b;\npub use b::{Thing, Other};\n",
        ),
        file("a.rs", Some("a"), "use crate::Thing;\n"),
        file(
            "b.rs",
            Some("b"),
            "use crate::a::helper;\n#[cfg(test)]\nmod tests { use crate::c; }\n",
        ),
    ];
    assert!(cycles(&module_graph(&files, false)).is_empty());
    assert_eq!(
        cycles(&module_graph(&files, true)),
        vec!["a -> b -> a".to_string()]
    );
    let direct = vec![
        files[0].clone(),
        file("a.rs", Some("a"), "use crate::b::Thing;\n"),
        files[2].clone(),
    ];
    assert_eq!(
        cycles(&module_graph(&direct, false)),
        vec!["a -> b -> a".to_string()]
    );
    let acyclic = vec![
        files[0].clone(),
        files[1].clone(),
        file("b.rs", Some("b"), ""),
    ];
    assert!(cycles(&module_graph(&acyclic, true)).is_empty());
}

#[test]
fn a_long_function_is_reported_and_its_test_module_is_not() {
    let body = "    let x = 1;\n".repeat(5);
    let text = format!(
        "pub fn short() {{\n}}\n\npub(crate) fn long() {{\n{body}}}\n#[cfg(test)]\nmod tests {{\n    fn in_tests() {{\n{body}    }}\n}}\n"
    );
    assert_eq!(long_functions(&text, 6), vec![("long".to_string(), 7)]);
    assert!(long_functions(&text, 7).is_empty());
}

#[test]
fn history_labels_are_found_and_ordinary_prose_is_not() {
    let session = ["ses", "sion"].concat();
    let text = format!(
        "Measured in the ninth {session} (model help{}) for (iss{} 12) at 14:05 UT{}.",
        "er)", "ue", "C"
    );
    let found = history_labels(&text);
    assert_eq!(found.len(), 4, "{found:?}");
    assert!(
        history_labels("A second pass; the helper thread; an issue with 5 UTC offsets.").is_empty()
    );
}
