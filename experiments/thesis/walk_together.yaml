# Castillo 2023 (MS thesis, chapter IV; ../shared/seeds/castillo_2023_thesis.txt), experiment 4.3 walk, all six groups together.
# Run by `make reproduce-thesis` (deficit.thesis) into results/thesis/walk_together/ and compared with the thesis.
# Walk episodes last 6.33 s (the built-in clip: 5 gait cycles), not the benchmark's 20 s, so that the
# whole reproduction stays within 20 minutes on 2 cores.
name: thesis_walk_together
model: humanoid
levels:
- 1.0
- 0.8
- 0.6
- 0.4
- 0.2
seeds: 3
motions:
- motion: walk
  duration_s: 6.33
  groups:
  - gluteus_maximus
  - gluteus_medius
  - hamstrings
  - tibialis_anterior
  - quadriceps
  - plantar_flexors
  together: true
