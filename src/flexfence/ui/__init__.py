"""Pictures and pages for people: previews now, the web dashboard later."""
