//! The layering rule of the README's layout, checked on the sources: each
//! module of `src/` may name (`crate::x`) only the modules below it, so
//! data flows one way and nothing below `pipeline` knows it or the
//! service exists. A new import that breaks the rule fails this test.
//!
//! Test code (items under `#[cfg(test)]`, and the files of test modules)
//! may also build its inputs from [`TEST_INPUTS`], which sits above the
//! surface types it builds; nothing else.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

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
    (
        "pipeline",
        &[
            "fit",
            "io",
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

/// The source without comments and string literals, which may name any
/// module (a doc link, an error message).
fn code_only(source: &str) -> String {
    let bytes = source.as_bytes();
    let mut out = String::with_capacity(source.len());
    let mut i = 0;
    while i < bytes.len() {
        if source[i..].starts_with("//") {
            while i < bytes.len() && bytes[i] != b'\n' {
                i += 1;
            }
        } else if source[i..].starts_with("/*") {
            let end = source[i + 2..]
                .find("*/")
                .map_or(bytes.len(), |e| i + 2 + e + 2);
            i = end;
        } else if bytes[i] == b'"' {
            i += 1;
            while i < bytes.len() && bytes[i] != b'"' {
                if bytes[i] == b'\\' {
                    i += 1;
                }
                i += 1;
            }
            i += 1;
        } else if source[i..].starts_with("r#\"") {
            let end = source[i + 3..]
                .find("\"#")
                .map_or(bytes.len(), |e| i + 3 + e + 2);
            i = end;
        } else {
            let c = source[i..].chars().next().expect("in bounds");
            // A char literal holding a quote must not open a string.
            if c == '\'' && source[i..].starts_with("'\"'") {
                i += 3;
                continue;
            }
            out.push(c);
            i += c.len_utf8();
        }
    }
    out
}

/// The crate modules a source names: `crate::x…` and `crate::{x, y…}`.
fn named_modules(source: &str) -> BTreeSet<String> {
    let code = code_only(source);
    let mut out = BTreeSet::new();
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect()
    };
    for (at, _) in code.match_indices("crate::") {
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_' || c == '$') {
            continue;
        }
        let rest = code[at + "crate::".len()..].trim_start();
        if let Some(group) = rest.strip_prefix('{') {
            let inner = &group[..group.find('}').unwrap_or(group.len())];
            for part in inner.split(',') {
                let name = ident(part.trim());
                if !name.is_empty() {
                    out.insert(name);
                }
            }
        } else {
            let name = ident(rest);
            if !name.is_empty() {
                out.insert(name);
            }
        }
    }
    out
}

/// `code` (comments and strings removed) split into the code outside
/// `#[cfg(test)]` items and the code inside them, with the names of the
/// test modules declared as `#[cfg(test)] mod name;` (their files are test
/// code whole).
fn split_test_code(code: &str) -> (String, String, Vec<String>) {
    let (mut main, mut test, mut test_modules) = (String::new(), String::new(), Vec::new());
    let mut rest = code;
    while let Some(at) = rest.find("#[cfg(test)]") {
        main.push_str(&rest[..at]);
        let item = &rest[at + "#[cfg(test)]".len()..];
        let trimmed = item.trim_start();
        let mod_decl = trimmed
            .strip_prefix("pub(crate) ")
            .or_else(|| trimmed.strip_prefix("pub "))
            .unwrap_or(trimmed)
            .strip_prefix("mod ");
        // The item ends at its first `;` outside braces, or where the
        // first brace it opens closes.
        let mut depth = 0usize;
        let mut end = item.len();
        for (i, c) in item.char_indices() {
            match c {
                '{' => depth += 1,
                '}' => {
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        end = i + 1;
                        break;
                    }
                }
                ';' if depth == 0 => {
                    end = i + 1;
                    break;
                }
                _ => {}
            }
        }
        if let Some(decl) = mod_decl {
            let name: String = decl
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if decl[name.len()..].trim_start().starts_with(';') {
                test_modules.push(name);
            }
        }
        test.push_str(&item[..end]);
        rest = &item[end..];
    }
    main.push_str(rest);
    (main, test, test_modules)
}

/// The imports of `module`'s source that break the rule; `all_test` when
/// the whole file is a test module.
fn violations_in(module: &str, source: &str, all_test: bool) -> Vec<String> {
    let allowed: BTreeSet<&str> = ALLOWED
        .iter()
        .find(|(m, _)| *m == module)
        .map(|(_, a)| a.iter().copied().collect())
        .unwrap_or_else(|| panic!("module {module} has no row in ALLOWED: add it in its layer"));
    let code = code_only(source);
    let (main, test, _) = if all_test {
        (String::new(), code, Vec::new())
    } else {
        split_test_code(&code)
    };
    let above = |named: &String| named != module && !allowed.contains(named.as_str());
    let mut out: BTreeSet<String> = named_modules(&main).into_iter().filter(above).collect();
    out.extend(
        named_modules(&test)
            .into_iter()
            .filter(|named| above(named) && named != TEST_INPUTS),
    );
    out.into_iter().collect()
}

fn violations(module: &str, source: &str) -> Vec<String> {
    violations_in(module, source, false)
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

#[test]
fn every_module_imports_only_the_layers_below_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    // The files of `#[cfg(test)] mod name;` declarations are test code.
    let mut test_files = BTreeSet::new();
    for file in &files {
        let source = std::fs::read_to_string(file).unwrap();
        let (_, _, modules) = split_test_code(&code_only(&source));
        let stem = file.file_stem().unwrap().to_str().unwrap();
        let dir = if ["mod", "lib", "main"].contains(&stem) {
            file.parent().unwrap().to_path_buf()
        } else {
            file.with_extension("")
        };
        for name in modules {
            test_files.insert(dir.join(format!("{name}.rs")));
            test_files.insert(dir.join(&name).join("mod.rs"));
        }
    }
    assert!(
        test_files.iter().any(|f| f.ends_with("octree/tests.rs")),
        "the walk finds the test modules"
    );
    let mut broken = Vec::new();
    let mut checked = 0;
    for file in &files {
        let relative = file.strip_prefix(&src).unwrap();
        let first = relative.components().next().unwrap().as_os_str();
        let module = first.to_str().unwrap().trim_end_matches(".rs");
        if module == "lib" || module == "main" {
            continue;
        }
        let source = std::fs::read_to_string(file).unwrap();
        for named in violations_in(module, &source, test_files.contains(file)) {
            broken.push(format!(
                "{} ({module}) imports crate::{named}",
                relative.display()
            ));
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
    for line in code_only(&lib).lines() {
        if let Some(name) = line.trim().strip_prefix("pub mod ") {
            let name = name.trim_end_matches(';').trim();
            assert!(
                ALLOWED.iter().any(|(m, _)| *m == name),
                "src/lib.rs declares `{name}`, which has no row in ALLOWED"
            );
        }
    }
}

#[test]
fn the_check_sees_every_form_of_import() {
    let upward = "use crate::pipeline::Progress;\n";
    assert_eq!(violations("octree", upward), ["pipeline"]);
    let grouped = "use crate::{mesh::Point, service::jobs};\n";
    assert_eq!(violations("fit", grouped), ["service"]);
    let inline = "fn f() { let _ = crate::pipeline::mesh::run_mesh; }\n";
    assert_eq!(violations("repair", inline), ["pipeline"]);
    // Comments, doc links and strings may name any module.
    let quoted = "/// see [`crate::pipeline`]\n// crate::service\nconst S: &str = \"crate::service\";\n/* crate::pipeline */\n";
    assert!(violations("octree", quoted).is_empty());
    // A module's own paths and the ones below it pass.
    let fine = "use crate::octree::Lattice;\nuse crate::mesh::Point;\nuse crate::run::Progress;\n";
    assert!(violations("octree", fine).is_empty());
    // An identifier ending in `crate` is not the crate root.
    assert!(violations("octree", "use foocrate::pipeline;\n").is_empty());
    // Test code may take the shapes as inputs, and nothing else above it.
    let test = "fn f() {}\n#[cfg(test)]\nmod tests {\n    use crate::shapes::icosphere;\n    fn g() { let _ = crate::pipeline::mesh::run_mesh; }\n}\nfn h() { let _ = crate::shapes::torus; }\n";
    assert_eq!(violations("surface", test), ["pipeline", "shapes"]);
    assert!(violations_in("surface", "use crate::shapes::torus;\n", true).is_empty());
    assert_eq!(
        violations_in("octree", "use crate::service::jobs;\n", true),
        ["service"]
    );
    let (_, _, modules) =
        split_test_code("#[cfg(test)]\nmod tests_mesh;\n#[cfg(test)]\nmod inline { }\n");
    assert_eq!(modules, ["tests_mesh"]);
}
