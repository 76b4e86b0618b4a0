"""Planning on the landmark map (Voronoi roadmap, visibility graph) and the pose controller."""
