//! Any bytes through the FEBio (FEB) volume mesh reader: typed errors only, never a
//! panic or a huge allocation; what it accepts passes the topology check and
//! survives a write/read round trip.
#![no_main]
use libfuzzer_sys::fuzz_target;
use roimesh::io::{read_volume, write_volume, VolumeFormat};

fuzz_target!(|data: &[u8]| {
    if let Ok(mesh) = read_volume(data, VolumeFormat::Feb) {
        assert!(mesh.check_topology().is_ok());
        let mut out = Vec::new();
        write_volume(&mesh, VolumeFormat::Vtu, &mut out).expect("writing to memory");
        let back = read_volume(&out, VolumeFormat::Vtu).expect("our own VTU reads back");
        assert_eq!(back.cells.len(), mesh.cells.len());
    }
});
