# Castillo 2023 (MS thesis, chapter IV; ../shared/seeds/castillo_2023_thesis.txt), experiment 4.5.2 jumping jacks: hip abduction / jumping group.
# Run by `make reproduce-thesis` (deficit.thesis) into results/thesis/jumping_jack_jump/ and compared with the thesis.
name: thesis_jumping_jack_jump
model: humanoid
levels:
- 1.0
- 0.8
- 0.6
- 0.4
- 0.2
seeds: 3
motions:
- motion: jumping_jack
  groups:
  - plantar_flexors
  - gluteus_medius
  - tibialis_anterior
  together: true
