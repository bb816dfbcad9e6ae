"""Importer for Lee et al. 2019 (MASS) characters: `--model mass:PATH`.

PATH is a directory holding `human.xml` and one muscle XML (`muscle*.xml`; with several, the one
named in the directory's `metadata.txt` `muscle_file` line), or the two files comma-separated
(skeleton first). Nothing of a MASS model ships with deficit: the files are read where the user
keeps them and the generated URDF goes to a cache outside the package:
`$DEFICIT_CACHE/mass/<sha256 of both inputs>/` (default `~/.cache/deficit`).

What is read, and how (the rules of MASS's DART builder and muscle code, re-implemented):
    skeleton   <Node name parent> with <Body type=Box|Sphere|Capsule mass size|radius,height>
               and a world <Transformation linear (row-major) translation> (orthonormalized column by
               column, Gram-Schmidt, as MASS does), and <Joint type=Free|Ball|Revolute|Weld> with a
               world <Transformation>, `axis` (revolute), `lower`/`upper`, `bvh`.
               Free root -> PyBullet floating base ("base", 0.1 g) with the root body fixed to it as
               link 0 (as deficit's humanoid); Ball -> spherical; Revolute -> revolute about the
               file's axis (rotated, and negated when its largest component is negative: MASS's
               knee +X becomes +Z, flexion negative, as the humanoid's knee); Weld -> fixed.
               Revolute limits become URDF limits (passive constraints, as DART enforces them in
               MASS); PyBullet has no spherical limits, so Ball limits are recorded but not
               enforced. No joint damping (MASS's DART joints have 0.4), no motors (disabled at load).
    frames     each link frame sits at its parent joint's origin with zero rotation at the rest
               pose (deficit's muscle layer assumes world-aligned rest frames); the collision box
               keeps the body's orientation (collision origin rpy) and mass/inertia are the box's.
               Every body gets its collision box, but as in MASS only contact="On" bodies (feet and
               toes) collide; a fall of the others is seen from their bounding boxes.
    world      MASS characters face +Z with their right at -X; deficit's convention is facing +X
               with the right at +Z (Y up in both). The importer rotates the whole model by +90°
               about Y (`SOURCE_TO_WORLD`); lengths, masses, moment arms are unchanged.
               BVH clips are converted with the same rotation (`MassModel.pose_from_bvh`).
    muscles    <Unit name f0 lm lt pen_angle lmax> with <Waypoint body p(world, rest pose)>.
               First and last waypoint: on their body. Intermediate waypoints (MASS's LBS rule):
               the body whose parent-joint origin is nearest (over all bodies) is found; if that
               distance d is below 0.08 m, the waypoint is blended between that body (weight
               1/sqrt(d)) and its parent body (weight 1/sqrt(d_parent), d_parent = distance to the
               parent's own joint origin), normalized; the root alone when the nearest joint is the
               root's. Otherwise it stays on the body the file names. (As in MASS the file's body is
               then ignored, even when the nearest joint belongs to another limb.)
               Normalized length: MASS computes l_mt = l / l_mt0 (rest length), l_m = l_mt - lt and
               f_l(l_m / lm); deficit's eq. 23 l̄ = (l / l_ori - l_Tnorm) / l_MTnorm is the same with
               l_Tnorm = lt and l_MTnorm = lm. f0 is taken as is (no mass scaling, calibration 1).
               pen_angle and lmax are read but, as in MASS, unused.
    names      "L_Gluteus_Medius1" -> muscle "gluteus_medius1_l" (base name gluteus_medius1, side
               left), groups: its family ("gluteus_medius", trailing digits dropped) plus the
               functional groups of `FAMILY_GROUPS`. `source` keeps the MASS name.

Modules: files (paths, metadata, the skeleton and muscle XML), muscles (names, groups, the LBS
waypoint rule, the muscle set), urdf (the cached URDF and loading it into PyBullet), importer
(MassModel, build_mass_model, mass_character).
"""
