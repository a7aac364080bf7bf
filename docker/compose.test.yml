# Override for `make compose-test`: the same topology with a small, fast configuration (a 100 mm
# store, tiny bundles for 8 and 64 antennas, a corner of the experiment grid).
services:
  trainer:
    command:
      - hynn
      - demo
      - --stages
      - prepare
      - --data
      - /data/ula-100mm
      - --grid-mm
      - "100"
      - --antennas
      - "8"
      - "64"
      - --profile
      - tiny
      - --epochs
      - "2"
      - --models
      - /models
  locator:
    environment:
      HYNN_ACCESS_LOG: "1"  # the drills read which replica served a frame
  simulator:
    command:
      - hynn
      - simulate
      - --api-key-file
      - /run/secrets/simulator_api_key
      - --url
      - http://proxy:8080
      - --store
      - /data/ula-100mm
      - --cases
      - TC1
      - TC3
      - --noise
      - none
      - high
      - --antennas
      - "8"
      - "64"
      - --kalman
      - "off"
      - tuned
      - --out
      - /results
    volumes:
      - ../results/compose-test:/results
