env:
  game: jumper
model:
  critic: baseline
