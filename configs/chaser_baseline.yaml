env:
  game: chaser
model:
  critic: baseline
