env:
  game: dodgeball
model:
  critic: dynamic
