//! Writes sample meshes in every format our writers produce, for checking
//! them with other tools (`scripts/check_with_vtk.py`):
//!
//!     cargo run --release --example write_samples -- /tmp/roimesh_samples
//!     python3 scripts/check_with_vtk.py /tmp/roimesh_samples

use roimesh::io::samples::{hex_block, mixed_mesh};
use roimesh::io::{write_msh22, write_volume_file, write_vtu_with, VolumeFormat, VtuEncoding};
use std::path::PathBuf;

fn main() -> std::io::Result<()> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "roimesh_samples".into()),
    );
    std::fs::create_dir_all(&dir)?;
    for (name, mesh) in [("mixed", mixed_mesh()), ("block", hex_block(4))] {
        for format in VolumeFormat::ALL {
            let path = dir.join(format!("{name}.{}", format.extension()));
            write_volume_file(&mesh, &Default::default(), &path)?;
            println!("{}", path.display());
        }
        let path = dir.join(format!("{name}_v22.msh"));
        write_msh22(&mesh, &mut std::fs::File::create(&path)?)?;
        println!("{}", path.display());
        for (suffix, encoding) in [
            ("ascii", VtuEncoding::Ascii),
            ("base64", VtuEncoding::InlineBase64),
        ] {
            let path = dir.join(format!("{name}_{suffix}.vtu"));
            write_vtu_with(&mesh, encoding, &mut std::fs::File::create(&path)?)?;
            println!("{}", path.display());
        }
    }
    Ok(())
}
