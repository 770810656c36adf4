//! The meshing run (thesis algorithm 4): surface → RoI → octree → balance →
//! transitions → (fitting) → quality.
