//! Prints `src/transition/searched.rs`, the precomputed centre-free
//! templates of the transition search (see `roimesh::transition::search`):
//! `cargo run --release --example transition_table > src/transition/searched.rs`.

fn main() {
    print!("{}", roimesh::transition::search::table_source());
}
