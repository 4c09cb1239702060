# The reader's site on GitHub Pages: `make site FULL=1` on every push to main, then deployed.
# make site installs the pinned stack into .venv, runs each lecture at its full budgets (the
# figures and the capstone's video readers should see; fast mode is for tests) and builds
# build/site/ with Sphinx; the pages need no network once served (MathJax is bundled).
# A run by hand can choose fast mode, to check the workflow quickly.
name: site

on:
  push:
    branches: [main]
  workflow_dispatch:
    inputs:
      fast:
        description: "run the lectures in fast mode (a quick check, not for readers)"
        type: boolean
        default: false

permissions:
  contents: read
  pages: write
  id-token: write

concurrency:
  group: pages
  cancel-in-progress: true

jobs:
  build:
    runs-on: ubuntu-latest
    timeout-minutes: 300
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: EGL, for the MuJoCo videos rendered headless
        run: sudo apt-get update -qq && sudo apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri
      - name: make site
        run: make site PYTHON=python3.11 ${{ !inputs.fast && 'FULL=1' || '' }}
      - uses: actions/upload-pages-artifact@v3
        with:
          path: build/site

  deploy:
    needs: build
    runs-on: ubuntu-latest
    environment:
      name: github-pages
      url: ${{ steps.deployment.outputs.page_url }}
    steps:
      - id: deployment
        uses: actions/deploy-pages@v4
