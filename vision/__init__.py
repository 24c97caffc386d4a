"""fbnav vision layer: geo-referenced maps, the camera model, reference-view rendering, the
simulated camera, and (vision issue) the localisers. Depends on :mod:`fusion` for shared types."""
