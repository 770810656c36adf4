//! The repair run (thesis 3.2.4, algorithms 1 and 2).
