# Table of contents. Chapters live in ../chapters and are executed into book/chapters/.
format: jb-book
root: intro
parts:
  - caption: The ladder
    chapters:
      - file: chapters/01_optical_models
      - file: chapters/02_volume_rendering
      - file: chapters/03_nerf_positional_encoding
      - file: chapters/04_hierarchical_sampling
      - file: chapters/05_voxel_grids
      - file: chapters/06_hash_encoding
      - file: chapters/07_head_avatars
      - file: chapters/08_face_tracking
  - caption: Reference
    chapters:
      - file: architecture
      - file: modules
      - file: glossary
      - file: bibliography
