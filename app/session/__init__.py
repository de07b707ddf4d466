"""The lab session: one folder, resumable stages, content-hash manifests.

    config     session.yaml and observations.json: readers, `rigcal session init`
    views      results/perview/views.json, the per-view results a session keeps
    manifests  what a finished stage read and wrote (manifests/<stage>.json)
    stages     the folder's layout and its stages, over rigcal.app.pipeline's functions
    runner     `rigcal session run | status`: order, up-to-date checks, lock, signals
"""
