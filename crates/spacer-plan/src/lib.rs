//! Angular-lattice A* over terrain costmaps and path metrics (Hausdorff distance, regrets).
#![deny(missing_docs)]
