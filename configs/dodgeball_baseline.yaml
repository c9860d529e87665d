env:
  game: dodgeball
model:
  critic: baseline
