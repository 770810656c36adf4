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
    let sphere = roimesh::surface::shapes::icosphere(roimesh::Point::new(0.0, 0.0, 0.0), 40.0, 3);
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
