env:
  game: dodgeball
model:
  critic: control
