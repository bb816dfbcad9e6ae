# Castillo 2023 (MS thesis, chapter IV; ../shared/seeds/castillo_2023_thesis.txt), experiment 4.4 balance on the right leg: right-leg (stance) group.
# Run by `make reproduce-thesis` (deficit.thesis) into results/thesis/balance_right_leg/ and compared with the thesis.
# Success is reported over the whole clip (+1 s hold) and by the thesis's criterion (alive 65 frames).
name: thesis_balance_right_leg
model: humanoid
levels:
- 1.0
- 0.8
- 0.6
- 0.4
- 0.2
seeds: 3
motions:
- motion: balance
  groups:
  - plantar_flexors
  - tibialis_anterior
  - gluteus_medius
  - gluteus_maximus
  - vastus_medialis
  together: true
  side:
  - right
