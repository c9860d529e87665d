env:
  game: climber
model:
  critic: baseline
