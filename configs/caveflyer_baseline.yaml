env:
  game: caveflyer
model:
  critic: baseline
