//! Procedural segmentation masks, texture banks and synthetic SPACER training scenes.
#![deny(missing_docs)]
