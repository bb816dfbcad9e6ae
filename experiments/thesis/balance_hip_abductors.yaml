# Castillo 2023 (MS thesis, chapter IV; ../shared/seeds/castillo_2023_thesis.txt), experiment Kendall et al. 2013 check: stance-side gluteus medius alone during single-leg balance.
# Run by `make reproduce-thesis` (deficit.thesis) into results/thesis/balance_hip_abductors/ and compared with the thesis.
# Success is reported over the whole clip (+1 s hold) and by the thesis's criterion (alive 65 frames).
name: thesis_balance_hip_abductors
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
  - gluteus_medius
  side:
  - right
