//! Prints the precomputed transition tables:
//! `cargo run --release --example transition_table > src/transition/searched.rs`
//! for the centre-free templates of the transition search (see
//! `roimesh::transition::search`), and
//! `cargo run --release --example transition_table -- chosen > src/transition/chosen.rs`
//! for every orbit's chosen template (see `roimesh::transition::chosen_source`).

fn main() {
    if std::env::args().nth(1).as_deref() == Some("chosen") {
        print!("{}", roimesh::transition::chosen_source());
    } else {
        print!("{}", roimesh::transition::search::table_source());
    }
}
