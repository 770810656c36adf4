//! The layering rule of the README's layout, checked on the sources: each
//! module of `src/` may name only the modules below it (by `crate::x`, or by
//! `super::` chains that climb to the crate root), so data flows one way
//! and nothing below `pipeline` knows it or the service exists. A new
//! import that breaks the rule fails this test.
//!
//! Test code (items under `#[cfg(test)]`, and the files of test modules)
//! may also build its inputs from [`TEST_INPUTS`], which sits above the
//! surface types it builds; nothing else.
//!
//! The sources are read as Rust tokens (`proc-macro2`'s lexer), so comments,
//! doc comments, strings and char literals never count, and paths inside
//! macro calls (`matches!(e, crate::x::Y)`) do.

use proc_macro2::{Delimiter, TokenStream, TokenTree};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Each top-level module and the modules it may import. Lower layers come
/// first; `main.rs` is the command line and uses the library by its name.
const ALLOWED: &[(&str, &[&str])] = &[
    ("run", &[]),
    ("mesh", &[]),
    ("quality", &["mesh"]),
    ("surface", &["mesh", "run"]),
    ("shapes", &["mesh", "surface"]),
    ("roi", &["mesh", "run", "surface"]),
    ("transition", &["mesh", "quality"]),
    (
        "octree",
        &["mesh", "quality", "roi", "run", "surface", "transition"],
    ),
    ("repair", &["mesh", "quality", "run", "surface"]),
    (
        "fit",
        &[
            "mesh",
            "octree",
            "quality",
            "repair",
            "roi",
            "run",
            "surface",
            "transition",
        ],
    ),
    ("io", &["mesh", "quality", "surface"]),
    ("labels", &["mesh", "run", "surface"]),
    (
        "pipeline",
        &[
            "fit",
            "io",
            "labels",
            "mesh",
            "octree",
            "quality",
            "repair",
            "roi",
            "run",
            "shapes",
            "surface",
            "transition",
        ],
    ),
    (
        "service",
        &[
            "fit",
            "io",
            "mesh",
            "octree",
            "pipeline",
            "quality",
            "repair",
            "roi",
            "run",
            "shapes",
            "surface",
            "transition",
        ],
    ),
];

/// What test code may import beyond its module's layer: the shapes built
/// in code that every stage's tests take as input.
const TEST_INPUTS: &str = "shapes";

/// A top-level module a source names, and whether test code names it.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Named {
    module: String,
    in_test: bool,
}

/// What one file's tokens name: the top-level modules its paths reach, and
/// the test modules it declares (`#[cfg(test)] mod name;`), as module paths.
#[derive(Default)]
struct Scan {
    named: BTreeSet<Named>,
    test_modules: Vec<Vec<String>>,
}

fn ident(token: Option<&TokenTree>) -> Option<String> {
    match token {
        Some(TokenTree::Ident(i)) => Some(i.to_string()),
        _ => None,
    }
}

fn is_punct(token: Option<&TokenTree>, c: char) -> bool {
    matches!(token, Some(TokenTree::Punct(p)) if p.as_char() == c)
}

/// Whether `tokens[at..]` starts with `::`.
fn is_path_sep(tokens: &[TokenTree], at: usize) -> bool {
    is_punct(tokens.get(at), ':') && is_punct(tokens.get(at + 1), ':')
}

/// The first segment of each path in a `{…}` group of a `use` tree.
fn group_heads(group: &TokenStream) -> Vec<String> {
    let tokens: Vec<TokenTree> = group.clone().into_iter().collect();
    let mut heads = Vec::new();
    let mut at_start = true;
    for token in &tokens {
        if is_punct(Some(token), ',') {
            at_start = true;
        } else if at_start {
            if let Some(name) = ident(Some(token)) {
                heads.push(name);
            }
            at_start = false;
        }
    }
    heads
}

/// Records the top-level module(s) a path from the crate root names: the
/// segment after `crate::`, or each path's first in a `{…}` group.
fn record_heads(after_root: Option<&TokenTree>, in_test: bool, out: &mut Scan) {
    let heads = match after_root {
        Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Brace => group_heads(&g.stream()),
        other => ident(other).into_iter().collect(),
    };
    for module in heads {
        out.named.insert(Named { module, in_test });
    }
}

/// Whether an attribute's bracket group is `cfg(test)`.
fn is_cfg_test(group: &TokenStream) -> bool {
    let tokens: Vec<TokenTree> = group.clone().into_iter().collect();
    match tokens.as_slice() {
        [TokenTree::Ident(cfg), TokenTree::Group(args)] if cfg == "cfg" => {
            let inner: Vec<TokenTree> = args.stream().into_iter().collect();
            matches!(inner.as_slice(), [TokenTree::Ident(t)] if t == "test")
        }
        _ => false,
    }
}

/// Scans `stream`, the body of module `module` (its path from the crate
/// root); `in_test` when the stream is test code.
fn scan_stream(stream: TokenStream, module: &[String], in_test: bool, out: &mut Scan) {
    let tokens: Vec<TokenTree> = stream.into_iter().collect();
    // `#[cfg(test)]` seen, its item not ended yet.
    let mut item_test = false;
    let mut i = 0;
    while i < tokens.len() {
        let test = in_test || item_test;
        match &tokens[i] {
            TokenTree::Punct(p) if p.as_char() == '#' => {
                let bracket = match tokens.get(i + 1) {
                    Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Bracket => Some(g),
                    // `#![…]`: an inner attribute.
                    Some(TokenTree::Punct(b)) if b.as_char() == '!' => match tokens.get(i + 2) {
                        Some(TokenTree::Group(g)) => {
                            i += 1;
                            Some(g)
                        }
                        _ => None,
                    },
                    _ => None,
                };
                if let Some(group) = bracket {
                    if is_cfg_test(&group.stream()) {
                        item_test = true;
                    } else {
                        scan_stream(group.stream(), module, test, out);
                    }
                    i += 2;
                    continue;
                }
                i += 1;
            }
            TokenTree::Punct(p) if p.as_char() == ';' => {
                item_test = false;
                i += 1;
            }
            TokenTree::Ident(word) if word == "mod" => {
                let Some(name) = ident(tokens.get(i + 1)) else {
                    i += 1;
                    continue;
                };
                let mut inner = module.to_vec();
                inner.push(name);
                match tokens.get(i + 2) {
                    Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Brace => {
                        scan_stream(g.stream(), &inner, test, out);
                        item_test = false;
                        i += 3;
                    }
                    _ => {
                        if test {
                            out.test_modules.push(inner);
                        }
                        i += 2;
                    }
                }
            }
            TokenTree::Ident(word) if word == "crate" && is_path_sep(&tokens, i + 1) => {
                record_heads(tokens.get(i + 3), test, out);
                i += 3;
            }
            TokenTree::Ident(word) if word == "super" => {
                // `super::super::…::x`: once the chain climbs past the
                // file's module path, `x` is a top-level module.
                let mut climbs = 0;
                let mut at = i;
                while ident(tokens.get(at)).as_deref() == Some("super")
                    && is_path_sep(&tokens, at + 1)
                {
                    climbs += 1;
                    at += 3;
                }
                if climbs >= module.len() {
                    record_heads(tokens.get(at), test, out);
                }
                i = at.max(i + 1);
            }
            TokenTree::Group(g) => {
                scan_stream(g.stream(), module, test, out);
                // A brace group at item level ends the item (`fn`, `impl`,
                // `mod`); a bracket or paren group does not.
                if g.delimiter() == Delimiter::Brace {
                    item_test = false;
                }
                i += 1;
            }
            _ => i += 1,
        }
    }
}

fn scan(source: &str, module: &[String], all_test: bool) -> Scan {
    let stream = TokenStream::from_str(source).expect("the source lexes");
    let mut out = Scan::default();
    scan_stream(stream, module, all_test, &mut out);
    out
}

/// The imports of module `path` (its module path; the first segment is its
/// layer) that break the rule; `all_test` when the whole file is test code.
fn violations_in(path: &[&str], source: &str, all_test: bool) -> Vec<String> {
    let top = path[0];
    let allowed: BTreeSet<&str> = ALLOWED
        .iter()
        .find(|(m, _)| *m == top)
        .map(|(_, a)| a.iter().copied().collect())
        .unwrap_or_else(|| panic!("module {top} has no row in ALLOWED: add it in its layer"));
    let path: Vec<String> = path.iter().map(|s| s.to_string()).collect();
    let named: BTreeSet<String> = scan(source, &path, all_test)
        .named
        .into_iter()
        .filter(|n| n.module != top && n.module != "self" && !allowed.contains(n.module.as_str()))
        .filter(|n| !(n.in_test && n.module == TEST_INPUTS))
        .map(|n| n.module)
        .collect();
    named.into_iter().collect()
}

fn violations(module: &str, source: &str) -> Vec<String> {
    violations_in(&[module], source, false)
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// A file's module path from `src/`: `fit/passes/relocate.rs` is
/// `fit::passes::relocate`, `fit/mod.rs` is `fit`.
fn module_path(relative: &Path) -> Vec<String> {
    let mut path: Vec<String> = relative
        .with_extension("")
        .components()
        .map(|c| c.as_os_str().to_str().unwrap().to_string())
        .collect();
    if path.last().is_some_and(|last| last == "mod") {
        path.pop();
    }
    path
}

#[test]
fn every_module_imports_only_the_layers_below_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let sources: Vec<(Vec<String>, String)> = files
        .iter()
        .map(|f| {
            (
                module_path(f.strip_prefix(&src).unwrap()),
                std::fs::read_to_string(f).unwrap(),
            )
        })
        .collect();
    // The files of `#[cfg(test)] mod name;` declarations are test code.
    let mut test_modules = BTreeSet::new();
    for (path, source) in &sources {
        test_modules.extend(scan(source, path, false).test_modules);
    }
    assert!(
        test_modules.contains(&vec!["octree".to_string(), "tests".to_string()]),
        "the walk finds the test modules: {test_modules:?}"
    );
    let mut broken = Vec::new();
    let mut checked = 0;
    for (path, source) in &sources {
        if ["lib", "main"].contains(&path[0].as_str()) {
            continue;
        }
        let all_test = (1..=path.len()).any(|n| test_modules.contains(&path[..n]));
        let segments: Vec<&str> = path.iter().map(String::as_str).collect();
        for named in violations_in(&segments, source, all_test) {
            broken.push(format!("{} imports crate::{named}", path.join("::")));
        }
        checked += 1;
    }
    assert!(
        checked > 100,
        "the walk finds the sources ({checked} files)"
    );
    assert!(
        broken.is_empty(),
        "imports against the layering (see ALLOWED in tests/layering.rs and the README's layout):\n{}",
        broken.join("\n")
    );
}

#[test]
fn every_top_level_module_has_a_layer() {
    let lib =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("src/lib.rs")).unwrap();
    let tokens: Vec<TokenTree> = TokenStream::from_str(&lib).unwrap().into_iter().collect();
    let mut declared = 0;
    for (i, token) in tokens.iter().enumerate() {
        if ident(Some(token)).as_deref() == Some("mod") {
            let name = ident(tokens.get(i + 1)).expect("a module name");
            assert!(
                ALLOWED.iter().any(|(m, _)| *m == name),
                "src/lib.rs declares `{name}`, which has no row in ALLOWED"
            );
            declared += 1;
        }
    }
    assert!(declared >= 12, "{declared} modules");
}

#[test]
fn the_check_sees_every_form_of_import() {
    let upward = "use crate::pipeline::Progress;\n";
    assert_eq!(violations("octree", upward), ["pipeline"]);
    let grouped = "use crate::{mesh::{Point, Cell}, service::jobs};\n";
    assert_eq!(violations("fit", grouped), ["service"]);
    let inline = "fn f() { let _ = crate::pipeline::mesh::run_mesh; }\n";
    assert_eq!(violations("repair", inline), ["pipeline"]);
    let spaced = "use crate :: pipeline :: Progress;\n";
    assert_eq!(violations("octree", spaced), ["pipeline"]);
    let in_macro =
        "fn f(e: E) -> bool { matches!(e, crate::pipeline::PipelineError::Cancelled) }\n";
    assert_eq!(violations("octree", in_macro), ["pipeline"]);
    // `super` chains that climb to the crate root name a top-level module;
    // shorter ones stay inside the file's own module.
    let climbing = "use super::super::service::jobs;\nuse super::tree::Tree;\n";
    assert_eq!(
        violations_in(&["octree", "refine"], climbing, false),
        ["service"]
    );
    assert!(violations_in(&["octree", "refine"], "use super::tree::Tree;\n", false).is_empty());
    assert_eq!(violations("roi", "use super::pipeline::X;\n"), ["pipeline"]);
    let nested = "mod inner { use super::super::pipeline::X; }\n";
    assert_eq!(violations("roi", nested), ["pipeline"]);
    // Comments, doc comments, strings, raw strings and chars never count.
    let quoted = "/// see [`crate::pipeline`]\n// crate::service\nconst S: &str = \"crate::service\\\"\";\nconst R: &str = r##\"crate::pipeline\"##;\nconst C: char = '\"';\nconst D: char = '{';\n/* crate::pipeline */\n";
    assert!(violations("octree", quoted).is_empty());
    let fine = "use crate::octree::Lattice;\nuse crate::mesh::Point;\nuse crate::run::Progress;\nuse crate::{self as root};\n";
    assert!(violations("octree", fine).is_empty());
    assert!(violations("octree", "use foocrate::pipeline;\n").is_empty());
    // Test code may take the shapes as inputs, and nothing else above it.
    let test = "fn f() {}\n#[cfg(test)]\nmod tests {\n    use crate::shapes::icosphere;\n    fn g() { let _ = crate::pipeline::mesh::run_mesh; }\n}\nfn h() { let _ = crate::shapes::torus; }\n";
    assert_eq!(violations("surface", test), ["pipeline", "shapes"]);
    let test_fn = "#[cfg(test)]\nfn sample() -> [u8; 3] { let _ = crate::shapes::torus; [0; 3] }\nuse crate::shapes::icosphere;\n";
    assert_eq!(violations("surface", test_fn), ["shapes"]);
    let test_use = "#[cfg(test)]\nuse crate::shapes::torus;\nuse crate::shapes::icosphere;\n";
    assert_eq!(violations("surface", test_use), ["shapes"]);
    assert!(violations_in(&["surface", "tests"], "use crate::shapes::torus;\n", true).is_empty());
    assert_eq!(
        violations_in(&["octree", "tests"], "use crate::service::jobs;\n", true),
        ["service"]
    );
    let declared = scan(
        "#[cfg(test)]\nmod tests_mesh;\nmod stage;\n#[cfg(test)]\nmod inline { }\n",
        &["octree".to_string()],
        false,
    );
    assert_eq!(
        declared.test_modules,
        [vec!["octree".to_string(), "tests_mesh".to_string()]]
    );
}
