//! The meshes run in the solvers they are written for (issue 18): the INP
//! deck of a fitted mesh with hexahedra, prisms, pyramids and tetrahedra,
//! with a material and a gravity step added as a user would, solved by
//! CalculiX (`ccx`, Debian's `calculix-ccx`, installed by `.ci/run`).

use std::path::Path;
use std::process::Command;

/// `ccx` if installed; without it the test is skipped, except under CI
/// (`CI=true`), where a missing solver is a failure.
fn calculix() -> Option<&'static str> {
    let found = Command::new("ccx")
        .arg("-v")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("Version"));
    if found {
        return Some("ccx");
    }
    assert!(
        std::env::var("CI").map_or(true, |v| v != "true"),
        "CalculiX (ccx) is missing under CI: .ci/run installs calculix-ccx"
    );
    eprintln!("skipped: CalculiX (ccx) is not installed (apt-get install calculix-ccx)");
    None
}

fn write_off(surface: &roimesh::surface::TriangleSurface, path: &Path) {
    let mut text = format!(
        "OFF\n{} {} 0\n",
        surface.vertices.len(),
        surface.triangles.len()
    );
    for v in &surface.vertices {
        text.push_str(&format!("{} {} {}\n", v.x, v.y, v.z));
    }
    for [a, b, c] in &surface.triangles {
        text.push_str(&format!("3 {a} {b} {c}\n"));
    }
    std::fs::write(path, text).unwrap();
}

/// The ids of a `*NSET` of the deck.
fn node_set(deck: &str, name: &str) -> Vec<usize> {
    let header = format!("*NSET, NSET={name}\n");
    let start = deck.find(&header).expect("the node set") + header.len();
    deck[start..]
        .lines()
        .take_while(|l| !l.starts_with('*'))
        .flat_map(|l| l.split(',').map(|f| f.trim().parse::<usize>().unwrap()))
        .collect()
}

/// The displacements CalculiX printed (`*NODE PRINT … U` to the .dat file).
fn displacements(dat: &str) -> Vec<[f64; 3]> {
    let start = dat
        .find("displacements (vx,vy,vz)")
        .unwrap_or_else(|| panic!("no displacement table in the .dat file:\n{dat}"));
    dat[start..]
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map_while(|l| {
            let v: Vec<f64> = l
                .split_whitespace()
                .map(|f| f.parse::<f64>())
                .collect::<Result<_, _>>()
                .ok()?;
            (v.len() == 4).then(|| [v[1], v[2], v[3]])
        })
        .collect()
}

#[test]
fn calculix_solves_a_gravity_step_on_the_fitted_mixed_mesh() {
    let Some(ccx) = calculix() else {
        return;
    };
    let work = tempfile::tempdir().unwrap();
    let sphere = roimesh::shapes::icosphere(roimesh::Point::new(0.0, 0.0, 0.0), 40.0, 3);
    let surface = work.path().join("organ.off");
    write_off(&sphere, &surface);
    let mesh_path = work.path().join("organ.inp");
    let status = Command::new(env!("CARGO_BIN_EXE_roimesh"))
        .args(["mesh", "--surface"])
        .arg(&surface)
        .args([
            "--roi",
            "sphere:30,0,0,15",
            "--node-budget",
            "4000",
            "--output",
        ])
        .arg(&mesh_path)
        .status()
        .unwrap();
    assert!(status.success());
    let mesh = roimesh::io::read_volume_file(&mesh_path).expect("our reader reads the deck back");
    let kinds = mesh.count_by_kind();
    assert!(
        kinds.iter().all(|(_, n)| *n > 0),
        "a mesh with every element kind: {kinds:?}"
    );
    let mut deck = std::fs::read_to_string(&mesh_path).unwrap();
    assert!(!deck.contains("C3D5"));
    // What a user adds: a soft tissue (mm, tonne, s: E = 3 kPa), the
    // lower boundary of the rest fixed, gravity, a light pressure on the
    // RoI's boundary surface (10 Pa), the displacements printed.
    let z_min = mesh
        .points
        .iter()
        .map(|p| p.z)
        .fold(f64::INFINITY, f64::min);
    let fixed: Vec<usize> = node_set(&deck, "BOUNDARY_REST")
        .into_iter()
        .filter(|&id| mesh.points[id - 1].z < z_min + 15.0)
        .collect();
    assert!(fixed.len() > 10, "{} fixed nodes", fixed.len());
    deck.push_str("*NSET, NSET=FIXED\n");
    for chunk in fixed.chunks(16) {
        let ids: Vec<String> = chunk.iter().map(usize::to_string).collect();
        deck.push_str(&format!("{}\n", ids.join(", ")));
    }
    deck.push_str(
        "*MATERIAL, NAME=TISSUE\n*ELASTIC\n0.003, 0.45\n*DENSITY\n1.04E-9\n\
         *SOLID SECTION, ELSET=ROI, MATERIAL=TISSUE\n*SOLID SECTION, ELSET=REST, MATERIAL=TISSUE\n\
         *BOUNDARY\nFIXED, 1, 3\n*STEP\n*STATIC\n*DLOAD\nROI, GRAV, 9810., 0., 0., -1.\n\
         REST, GRAV, 9810., 0., 0., -1.\n*DSLOAD\nSURFACE_ROI, P, 1.E-5\n*NODE PRINT, NSET=BOUNDARY_ROI\nU\n*END STEP\n",
    );
    std::fs::write(work.path().join("gravity.inp"), &deck).unwrap();
    let run = Command::new(ccx)
        .args(["-i", "gravity"])
        .current_dir(work.path())
        .env("OMP_NUM_THREADS", "2")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "ccx failed:\n{log}");
    assert!(
        !log.contains("*ERROR") && !log.contains("*WARNING"),
        "CalculiX reported an error or a warning (every set and surface of the deck must read):\n{log}"
    );
    let dat = std::fs::read_to_string(work.path().join("gravity.dat")).unwrap();
    assert!(
        !dat.trim().is_empty(),
        "an empty .dat file; the solver's log:\n{log}"
    );
    let u = displacements(&dat);
    assert_eq!(u.len(), node_set(&deck, "BOUNDARY_ROI").len(), "{dat}");
    let largest = u
        .iter()
        .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
        .fold(0.0, f64::max);
    assert!(
        u.iter().flatten().all(|x| x.is_finite()) && largest > 1e-6,
        "largest displacement {largest}"
    );
    // Gravity pulls down: the RoI's boundary sags, on the whole.
    let mean_z = u.iter().map(|v| v[2]).sum::<f64>() / u.len() as f64;
    assert!(mean_z < 0.0, "mean vertical displacement {mean_z}");
    eprintln!(
        "CalculiX: {} nodes, {} cells ({kinds:?}), {} fixed; largest displacement of the RoI's boundary {largest:.3} mm, mean vertical {mean_z:.3} mm",
        mesh.points.len(),
        mesh.cells.len(),
        fixed.len()
    );
}

/// FEBio's shape-function derivatives (∂N/∂r, ∂N/∂s, ∂N/∂t per node) at a
/// reference point, and its Gauss points with weights, for each linear solid
/// (FEBio's `FESolidElementShape.cpp` and `FEElementTraits.cpp`; written
/// here from the formulas, independent of roimesh's quality code).
mod febio_shapes {
    pub type Derivatives = Vec<[f64; 3]>;

    pub fn gauss(ty: &str) -> Vec<([f64; 3], f64)> {
        let g = 1.0 / 3f64.sqrt();
        let mut cube: Vec<([f64; 3], f64)> = Vec::new();
        for t in [-g, g] {
            for s in [-g, g] {
                for r in [-g, g] {
                    cube.push(([r, s, t], 1.0));
                }
            }
        }
        match ty {
            "hex8" | "pyra5" => cube,
            "penta6" => [-g, g]
                .iter()
                .flat_map(|&t| {
                    [
                        [1.0 / 6.0, 1.0 / 6.0],
                        [2.0 / 3.0, 1.0 / 6.0],
                        [1.0 / 6.0, 2.0 / 3.0],
                    ]
                    .map(|[r, s]| ([r, s, t], 1.0 / 6.0))
                })
                .collect(),
            "tet4" => vec![([0.25, 0.25, 0.25], 1.0 / 6.0)],
            other => panic!("no shape functions for {other}"),
        }
    }

    pub fn derivatives(ty: &str, [r, s, t]: [f64; 3]) -> Derivatives {
        match ty {
            "hex8" => {
                let corners = [
                    [-1., -1., -1.],
                    [1., -1., -1.],
                    [1., 1., -1.],
                    [-1., 1., -1.],
                    [-1., -1., 1.],
                    [1., -1., 1.],
                    [1., 1., 1.],
                    [-1., 1., 1.],
                ];
                corners
                    .iter()
                    .map(|[a, b, c]| {
                        [
                            a * (1. + b * s) * (1. + c * t) / 8.,
                            (1. + a * r) * b * (1. + c * t) / 8.,
                            (1. + a * r) * (1. + b * s) * c / 8.,
                        ]
                    })
                    .collect()
            }
            "pyra5" => {
                // The base as a brick's bottom face, the apex N5 = (1 + t)/2.
                let base = [[-1., -1.], [1., -1.], [1., 1.], [-1., 1.]];
                let mut d: Derivatives = base
                    .iter()
                    .map(|[a, b]| {
                        [
                            a * (1. + b * s) * (1. - t) / 8.,
                            (1. + a * r) * b * (1. - t) / 8.,
                            -(1. + a * r) * (1. + b * s) / 8.,
                        ]
                    })
                    .collect();
                d.push([0., 0., 0.5]);
                d
            }
            "penta6" => {
                let tri = [[-1., -1.], [1., 0.], [0., 1.]]; // ∂/∂r, ∂/∂s of 1-r-s, r, s
                let value = [1. - r - s, r, s];
                let mut d = Vec::new();
                for (sign, c) in [(-1.0, 1. - t), (1.0, 1. + t)] {
                    for k in 0..3 {
                        d.push([
                            0.5 * tri[k][0] * c,
                            0.5 * tri[k][1] * c,
                            0.5 * sign * value[k],
                        ]);
                    }
                }
                d
            }
            "tet4" => vec![[-1., -1., -1.], [1., 0., 0.], [0., 1., 0.], [0., 0., 1.]],
            other => panic!("no shape functions for {other}"),
        }
    }

    /// det ∂x/∂(r,s,t) of an element with corner coordinates `x`.
    pub fn jacobian(ty: &str, x: &[[f64; 3]], at: [f64; 3]) -> f64 {
        let d = derivatives(ty, at);
        assert_eq!(d.len(), x.len(), "{ty} with {} nodes", x.len());
        let mut j = [[0.0; 3]; 3];
        for (xa, da) in x.iter().zip(&d) {
            for row in 0..3 {
                for col in 0..3 {
                    j[row][col] += xa[row] * da[col];
                }
            }
        }
        j[0][0] * (j[1][1] * j[2][2] - j[1][2] * j[2][1])
            - j[0][1] * (j[1][0] * j[2][2] - j[1][2] * j[2][0])
            + j[0][2] * (j[1][0] * j[2][1] - j[1][1] * j[2][0])
    }
}

/// An FEBio deck read with a plain XML parser, not roimesh's reader.
#[derive(Default)]
struct FebDeck {
    comments: Vec<String>,
    nodes: std::collections::BTreeMap<usize, [f64; 3]>,
    /// (block name, type, element id, node ids)
    elements: Vec<(String, String, usize, Vec<usize>)>,
    element_sets: std::collections::HashMap<String, Vec<usize>>,
    node_sets: std::collections::HashMap<String, Vec<usize>>,
    /// surface name → facets (node ids)
    surfaces: std::collections::HashMap<String, Vec<Vec<usize>>>,
    materials: Vec<String>,
    /// (Elements block, material)
    domains: Vec<(String, String)>,
}

fn parse_feb(text: &str) -> FebDeck {
    use quick_xml::events::Event;
    let mut reader = quick_xml::Reader::from_str(text);
    let mut deck = FebDeck::default();
    let mut path: Vec<(String, Vec<(String, String)>)> = Vec::new();
    let mut content = String::new();
    let list = |t: &str| -> Vec<usize> {
        t.split(',')
            .map(|v| v.trim().parse().unwrap_or_else(|_| panic!("id {v:?}")))
            .collect()
    };
    loop {
        let event = reader.read_event().expect("well-formed XML");
        match event {
            Event::Eof => break,
            Event::Comment(c) => deck
                .comments
                .push(String::from_utf8_lossy(c.as_bytes()).into_owned()),
            Event::Start(ref e) | Event::Empty(ref e) => {
                let empty = matches!(event, Event::Empty(_));
                let attrs: Vec<(String, String)> = e
                    .attributes()
                    .flatten()
                    .map(|a| (a.key.as_ref().to_string(), a.value.to_string()))
                    .collect();
                let get = |k: &str| attrs.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone());
                match e.name().as_ref() {
                    "material" => deck.materials.push(get("name").unwrap()),
                    "SolidDomain" => deck
                        .domains
                        .push((get("name").unwrap(), get("mat").unwrap())),
                    _ => {}
                }
                content.clear();
                if !empty {
                    path.push((e.name().as_ref().to_string(), attrs));
                }
            }
            Event::Text(t) => content.push_str(std::str::from_utf8(t.as_bytes()).unwrap()),
            Event::End(_) => {
                let (name, attrs) = path.pop().unwrap();
                let get = |k: &str| attrs.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone());
                let parent = path.last().map(|(n, a)| (n.clone(), a.clone()));
                match name.as_str() {
                    "node" => {
                        let v: Vec<f64> = content
                            .split(',')
                            .map(|x| x.trim().parse().unwrap())
                            .collect();
                        deck.nodes
                            .insert(get("id").unwrap().parse().unwrap(), [v[0], v[1], v[2]]);
                    }
                    "elem" => {
                        let (_, block) = parent.unwrap();
                        let battr = |k: &str| block.iter().find(|(n, _)| n == k).unwrap().1.clone();
                        deck.elements.push((
                            battr("name"),
                            battr("type"),
                            get("id").unwrap().parse().unwrap(),
                            list(&content),
                        ));
                    }
                    "ElementSet" => {
                        deck.element_sets
                            .insert(get("name").unwrap(), list(&content));
                    }
                    "NodeSet" => {
                        deck.node_sets.insert(get("name").unwrap(), list(&content));
                    }
                    "tri3" | "quad4" => {
                        let (_, surface) = parent.unwrap();
                        let sname = surface.iter().find(|(n, _)| n == "name").unwrap().1.clone();
                        deck.surfaces.entry(sname).or_default().push(list(&content));
                    }
                    _ => {}
                }
                content.clear();
            }
            _ => {}
        }
    }
    deck
}

#[test]
fn the_febio_deck_has_febio_s_node_orders_sets_and_outward_surfaces() {
    let work = tempfile::tempdir().unwrap();
    let sphere = roimesh::shapes::icosphere(roimesh::Point::new(0.0, 0.0, 0.0), 40.0, 3);
    let surface = work.path().join("organ.off");
    write_off(&sphere, &surface);
    let deck_path = work.path().join("organ.feb");
    let status = Command::new(env!("CARGO_BIN_EXE_roimesh"))
        .args(["mesh", "--surface"])
        .arg(&surface)
        .args([
            "--roi",
            "sphere:30,0,0,12",
            "--roi",
            "sphere:-30,0,0,12",
            "--node-budget",
            "5000",
            "--units",
            "mm",
            "--output",
        ])
        .arg(&deck_path)
        .arg("--report")
        .arg(work.path().join("report.json"))
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(&deck_path).unwrap();
    let ours = roimesh::io::read_volume_file(&deck_path).expect("our reader reads the deck back");
    let deck = parse_feb(&text);
    assert!(
        deck.comments
            .iter()
            .any(|c| c.contains("units mm") && c.contains(roimesh::io::ROIMESH_VERSION)),
        "{:?}",
        deck.comments
    );
    // Counts: every cell once, by FEBio type as by our kinds.
    assert_eq!(deck.nodes.len(), ours.points.len());
    assert_eq!(deck.elements.len(), ours.cells.len());
    let kinds = ours.count_by_kind();
    for (kind, ty) in [
        (roimesh::CellKind::Hexahedron, "hex8"),
        (roimesh::CellKind::Prism, "penta6"),
        (roimesh::CellKind::Pyramid, "pyra5"),
        (roimesh::CellKind::Tetrahedron, "tet4"),
    ] {
        let n = deck.elements.iter().filter(|e| e.1 == ty).count();
        let want = kinds
            .iter()
            .find(|(k, _)| *k == kind)
            .map_or(0, |(_, n)| *n);
        assert_eq!(n, want, "{ty}");
        assert!(n > 0, "a mesh with {ty} elements");
    }
    // Node orders: det J > 0 at every Gauss point FEBio integrates, with
    // FEBio's shape functions, and the volumes add up to ours.
    let mut volume = 0.0;
    let mut worst = f64::INFINITY;
    for (block, ty, id, nodes) in &deck.elements {
        let x: Vec<[f64; 3]> = nodes.iter().map(|n| deck.nodes[n]).collect();
        for (at, w) in febio_shapes::gauss(ty) {
            let det = febio_shapes::jacobian(ty, &x, at);
            worst = worst.min(det);
            assert!(
                det > 0.0,
                "element {id} ({ty}, block {block}): det J {det} at {at:?}"
            );
            volume += det * w;
        }
    }
    let our_volume = roimesh::quality::QualityReport::evaluate(&ours, 30.0).total_volume;
    assert!(
        (volume - our_volume).abs() < 1e-9 * our_volume,
        "FEBio's volume {volume} against ours {our_volume}"
    );
    // FEBio's own rules (its reader, FEBioMeshSection4.cpp): element ids
    // unique and increasing within a block, no set named as a block (a
    // block is a set of its name already), no empty set, no `--` in a comment.
    let mut ids: Vec<usize> = deck.elements.iter().map(|e| e.2).collect();
    for pair in deck.elements.windows(2).filter(|w| w[0].0 == w[1].0) {
        assert!(pair[0].2 < pair[1].2, "ids decrease within {}", pair[0].0);
    }
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), deck.elements.len(), "element ids are unique");
    for (name, members) in &deck.element_sets {
        assert!(!members.is_empty(), "empty element set {name}");
        assert!(
            deck.elements.iter().all(|e| &e.0 != name),
            "set {name} is also a block"
        );
    }
    assert!(deck.node_sets.values().all(|m| !m.is_empty()));
    assert!(deck.comments.iter().all(|c| !c.contains("--")));
    // Every block is a domain of a defined material.
    let blocks: std::collections::BTreeSet<&String> = deck.elements.iter().map(|e| &e.0).collect();
    assert_eq!(blocks.len(), deck.domains.len());
    for (block, material) in &deck.domains {
        assert!(blocks.contains(block), "{block}");
        assert!(deck.materials.contains(material), "{material}");
    }
    // Sets: the regions partition the cells, the two RoIs are disjoint and
    // inside "roi", the boundary node sets inside "boundary".
    let set = |n: &str| -> std::collections::BTreeSet<usize> {
        deck.element_sets
            .get(n)
            .unwrap_or_else(|| panic!("element set {n}"))
            .iter()
            .copied()
            .collect()
    };
    let (roi, rest, roi_1, roi_2) = (set("roi"), set("rest"), set("roi_1"), set("roi_2"));
    assert_eq!(roi.len() + rest.len(), deck.elements.len());
    assert!(roi.is_disjoint(&rest));
    assert!(!roi_1.is_empty() && !roi_2.is_empty() && roi_1.is_disjoint(&roi_2));
    assert_eq!(
        roi_1
            .union(&roi_2)
            .copied()
            .collect::<std::collections::BTreeSet<_>>(),
        roi
    );
    for id in &roi_1 {
        assert!(
            ours.points[ours.cells[id - 1].nodes()[0] as usize].x > 0.0,
            "RoI 1 is at x = 30"
        );
    }
    let boundary: std::collections::BTreeSet<usize> =
        deck.node_sets["boundary"].iter().copied().collect();
    for part in ["boundary_roi", "boundary_rest"] {
        assert!(
            deck.node_sets[part].iter().all(|n| boundary.contains(n)),
            "{part}"
        );
    }
    // Surfaces: each facet is a face of one element and its right-hand
    // normal points away from that element's centre.
    let mut owner: std::collections::HashMap<Vec<usize>, usize> = std::collections::HashMap::new();
    for (i, e) in deck.elements.iter().enumerate() {
        let n = &e.3;
        let faces: Vec<Vec<usize>> = match e.1.as_str() {
            "tet4" => vec![
                vec![n[0], n[1], n[2]],
                vec![n[0], n[1], n[3]],
                vec![n[1], n[2], n[3]],
                vec![n[0], n[2], n[3]],
            ],
            _ => {
                let kind = ours.cells[e.2 - 1].kind;
                kind.faces()
                    .iter()
                    .map(|f| f.iter().map(|&l| n[l]).collect())
                    .collect()
            }
        };
        for mut f in faces {
            f.sort_unstable();
            owner.insert(f, i);
        }
    }
    let mut facets = 0;
    for (name, list) in &deck.surfaces {
        for facet in list {
            let mut key = facet.clone();
            key.sort_unstable();
            let e = &deck.elements[*owner
                .get(&key)
                .unwrap_or_else(|| panic!("{name}: facet {facet:?} is no element's face"))];
            let p: Vec<[f64; 3]> = facet.iter().map(|n| deck.nodes[n]).collect();
            let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
            let (u, v) = (sub(p[1], p[0]), sub(p[p.len() - 1], p[0]));
            let normal = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let centre = |pts: Vec<[f64; 3]>| {
                let k = pts.len() as f64;
                pts.iter().fold([0.0; 3], |s, q| {
                    [s[0] + q[0] / k, s[1] + q[1] / k, s[2] + q[2] / k]
                })
            };
            let out = sub(
                centre(p.clone()),
                centre(e.3.iter().map(|n| deck.nodes[n]).collect()),
            );
            let dot = normal[0] * out[0] + normal[1] * out[1] + normal[2] * out[2];
            assert!(
                dot > 0.0,
                "{name}: facet {facet:?} faces into element {}",
                e.2
            );
            facets += 1;
        }
    }
    assert_eq!(facets, ours.boundary_faces().len());
    eprintln!(
        "FEBio deck: {} nodes, {} elements ({kinds:?}), volume {volume:.1} mm³, smallest det J at a Gauss point {worst:.4}, {facets} boundary facets, RoI sets {} + {}",
        deck.nodes.len(),
        deck.elements.len(),
        roi_1.len(),
        roi_2.len()
    );
}
